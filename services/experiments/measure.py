"""Pure measurements over training rows and evaluation traces (numpy, no I/O).

The experiments read two kinds of data: the trainer's episode rows (``metrics.jsonl``) and
step-by-step traces of single episodes (the trainer's ``traces.jsonl``, or ``trace_episode`` on
a finished model). Everything here turns those into the numbers a report prints.
"""

from __future__ import annotations

import numpy as np

from services.env.rollout import StepTrace, rollout
from services.env.world import World


def column(rows: list[dict], key: str) -> np.ndarray:
    """One metric over episodes as floats (NaN where a row lacks it)."""
    return np.array([float(r[key]) if isinstance(r.get(key), (int, float)) else np.nan for r in rows])


def tail_mean(rows: list[dict], key: str, n: int) -> float:
    """Mean of ``key`` over the last ``n`` episodes (where a run "ended up")."""
    values = column(rows, key)[-n:]
    return float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")


def first_reaching(values: np.ndarray, level: float) -> int | None:
    """Index of the first value at or above ``level`` (None if never)."""
    hit = np.flatnonzero(np.asarray(values) >= level)
    return int(hit[0]) if hit.size else None


def spread(values: list[float] | np.ndarray) -> dict[str, float]:
    """Mean, standard deviation, min and max (over seeds or episodes)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": float("nan"), "std": float("nan"), "min": float("nan"), "max": float("nan"), "n": 0}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "min": float(v.min()),
        "max": float(v.max()),
        "n": int(v.size),
    }


def seed_band(curves: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max over seeds of curves of possibly different lengths (cut to the shortest)."""
    n = min(len(c) for c in curves)
    stack = np.stack([np.asarray(c[:n], dtype=float) for c in curves])
    return stack.mean(axis=0), stack.min(axis=0), stack.max(axis=0)


def smooth(values: np.ndarray, n: int) -> np.ndarray:
    """Trailing mean over ``n`` episodes (fewer at the start), NaNs ignored."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    csum = np.concatenate([[0.0], np.cumsum(np.where(ok, v, 0.0))])
    ccount = np.concatenate([[0], np.cumsum(ok)])
    hi = np.arange(1, len(v) + 1)
    lo = np.maximum(hi - n, 0)
    count = ccount[hi] - ccount[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (csum[hi] - csum[lo]) / np.maximum(count, 1), np.nan)


def trace_episode(world: World, policy, seed: int) -> dict:
    """One evaluation episode step by step: survivors found, coverage %, collisions and detections.

    Returns the world's full end-of-episode metrics plus the per-step series and
    ``steps_to_90``: the first step at which 90 % of the survivors had been found (None if never);
    ``altitude_share``: the share of UAV-steps flown at each altitude (where the camera sees most
    is a policy's choice, and it explains survivors found).
    """
    trace, collisions = StepTrace(), []
    altitude = np.zeros(world.cfg.size_z, dtype=np.int64)

    def record(world: World, info: dict | None) -> None:
        if info is None:
            return
        trace.add(world)
        altitude[:] += np.bincount(world.pos[: world.uavs_per_env, 2], minlength=world.cfg.size_z)
        collisions.append(int((info["collisions"] > 0).sum() + info["strikes"].sum()))

    metrics = rollout(world, policy, seed, record)
    step90 = first_reaching(np.array(trace.found) / max(world.cfg.survivors, 1), 0.9)
    metrics.update(
        {
            "found_per_step": trace.found,
            "coverage_per_step": trace.coverage,
            "collisions_per_step": collisions,
            "detections_per_step": trace.detections_per_step,
            "steps_to_90": None if step90 is None else step90 + 1,
            "altitude_share": (altitude / max(altitude.sum(), 1)).round(4).tolist(),  # UAV-steps at each z
        }
    )
    return metrics


def margin_verdict(higher: list[float] | np.ndarray, lower: list[float] | np.ndarray) -> str:
    """Verdict on "``higher`` is above ``lower``", from samples of each (per seed, or per episode).

    "agrees" only when the mean difference exceeds the spread (the larger standard deviation of the
    two samples): a difference inside the seed-to-seed noise is "partly", and one the wrong way
    "differs". Infinite samples (a level never reached) count as larger than any finite one.
    """
    a, b = np.asarray(higher, dtype=float), np.asarray(lower, dtype=float)
    a, b = a[~np.isnan(a)], b[~np.isnan(b)]
    if not a.size or not b.size:
        return "not comparable"
    if np.isinf(a).any() or np.isinf(b).any():
        fa, fb = np.isinf(a).mean(), np.isinf(b).mean()
        if fa == fb == 1:
            return "not comparable"  # neither ever got there
        if fa == 1 and fb == 0:
            return "agrees"  # every sample of one never got there, every one of the other did
        return "differs" if a.mean() <= b.mean() else "partly"
    diff = float(a.mean() - b.mean())
    noise = max(float(a.std()), float(b.std()))
    return "agrees" if diff > noise else "partly" if diff > 0 else "differs"


def chain_verdict(groups: list[list[float] | np.ndarray]) -> str:
    """Verdict on ``groups[0] > groups[1] > ...``: agrees when every link agrees by more than the spread."""
    return combine([margin_verdict(a, b) for a, b in zip(groups, groups[1:], strict=False)])


def combine(verdicts: list[str]) -> str:
    """One verdict from several comparisons: agrees only if every one agrees, differs if every one differs."""
    if all(v == "agrees" for v in verdicts):
        return "agrees"
    return "differs" if all(v == "differs" for v in verdicts) else "partly"
