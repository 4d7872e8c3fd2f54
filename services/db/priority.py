"""Who needs help first: a priority score in [0, 1] per survivor.

The score is a weighted sum of four terms, each in [0, 1], with weights that sum to 1::

    priority = w_emotion  * distress(emotion)
             + w_stale    * (1 - exp(-since_last_seen / stale_scale_s))
             + w_immobile * [seen for >= immobile_after_s without moving beyond immobile_radius_cells]
             + w_damage   * exp(-distance_to_nearest_severe_damage / damage_scale_cells)

* **Distress** is the expected distress of the survivor's (smoothed) emotion distribution under
  :data:`DISTRESS`: fear, sadness, anger, disgust and surprise rank above neutral and happy, because they
  are what a person in danger, pain or shock shows. An unknown emotion counts as neutral: no evidence of
  distress, yet not the reassurance of a happy face. It carries the largest weight because it is the only
  direct sign of the person's state; it is also the noisiest, hence the smoothing of reacquainted
  sightings: ``new = (1 - a) * old + a * scores``.
* **Staleness** grows the longer nobody has seen the survivor: the last known state is ageing and may
  have worsened. It saturates, so one forgotten survivor does not outrank everybody else forever.
* **Immobility**: someone who stays in place for a minute under a swarm of UAVs may be trapped or injured.
  It is a yes/no term, since a long stay is not much more alarming than a sufficient one.
* **Damage**: nearness to a severely damaged building (collapse, fire, aftershocks). It decays with distance
  and is 0 when no severe building is known, so an undamaged area never raises the score.

A score at or above ``alert_threshold`` raises an alert. With the default weights, emotion alone cannot
(a terrified survivor, freshly seen and moving, far from damage, scores 0.45); it takes a second sign.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from services.common.codec import EMOTIONS
from services.common.config import ConfigError, check, setting

DISTRESS = MappingProxyType({"angry": 0.6, "disgust": 0.5, "fear": 1.0, "happy": 0.0, "neutral": 0.1,
                             "sad": 0.8, "surprise": 0.4})
_DISTRESS = np.array([DISTRESS[e] for e in EMOTIONS])
_CHUNK_PAIRS = 1 << 20  # survivor x building pairs per block in nearest_severe


@dataclass(frozen=True)
class PriorityConfig:
    """Weights and scales of the priority score; see the module docstring for the formula."""

    w_emotion: float = setting(0.45, 0.0, 1.0)
    w_stale: float = setting(0.2, 0.0, 1.0)
    w_immobile: float = setting(0.2, 0.0, 1.0)
    w_damage: float = setting(0.15, 0.0, 1.0)
    stale_scale_s: float = setting(300.0, 1e-6, 1e9, doc="time since last seen: 1 - exp(-since / scale)")
    damage_scale_cells: float = setting(5.0, 1e-6, 1e9, doc="nearness to severe damage: exp(-d / scale)")
    immobile_after_s: float = setting(60.0, 0.0, 1e9, doc="seen over at least this long ...")
    immobile_radius_cells: float = setting(1.0, 0.0, 1e9, doc="... within this of the first position")
    alert_threshold: float = setting(0.5, 0.0, 1.0, doc="priority at or above this raises an alert")
    emotion_smoothing: float = setting(0.5, 1e-6, 1.0, doc="EMA factor of reacquainted emotion scores")

    def __post_init__(self) -> None:
        check(self)
        total = self.w_emotion + self.w_stale + self.w_immobile + self.w_damage
        if abs(total - 1.0) > 1e-6:
            raise ConfigError(f"w_emotion + w_stale + w_immobile + w_damage: must sum to 1, got {total!r}")


def _known(emotion: np.ndarray) -> np.ndarray:
    """Rows that hold an emotion: finite, non-negative and not all zero."""
    return np.isfinite(emotion).all(axis=1) & (np.nan_to_num(emotion) >= 0).all(axis=1) & (emotion.sum(axis=1) > 0)


def _emotions(emotion: np.ndarray | None, n: int | None = None) -> np.ndarray:
    if emotion is None:
        return np.full((n or 0, len(EMOTIONS)), np.nan)
    e = np.asarray(emotion, np.float64)
    return e.reshape(-1, len(EMOTIONS))


def distress(emotion: np.ndarray) -> np.ndarray:
    """(S, 7) emotion scores -> (S,) expected distress in [0, 1]; unknown rows (zeros/NaN) count as neutral.

    Scores are renormalised per row, so unnormalised classifier outputs are fine.
    """
    e = _emotions(emotion)
    ok = _known(e)
    out = np.full(len(e), DISTRESS["neutral"])
    if ok.any():
        k = e[ok]
        out[ok] = (k @ _DISTRESS) / k.sum(axis=1)  # a mean of values in [0, 1]: in [0, 1]
    return out


def immobile(first_seen: np.ndarray, last_seen: np.ndarray, max_disp_cells: np.ndarray,
             cfg: PriorityConfig) -> np.ndarray:
    """True where a survivor was seen over at least ``immobile_after_s`` and never farther than
    ``immobile_radius_cells`` from its first position (NaN displacement: unknown, so False)."""
    span = np.asarray(last_seen, np.float64) - np.asarray(first_seen, np.float64)
    disp = np.asarray(max_disp_cells, np.float64)
    return (span >= cfg.immobile_after_s) & (disp <= cfg.immobile_radius_cells)


def nearest_severe(pos: np.ndarray, severe: np.ndarray) -> np.ndarray:
    """(S, 2) survivor positions, (D, 2) severely damaged buildings -> (S,) distance in cells to the nearest
    one, inf when D == 0. Blocks of rows keep the S x D temporary under ~``_CHUNK_PAIRS`` pairs."""
    p = np.asarray(pos, np.float64).reshape(-1, 2)  # float: cells as uint8 must not wrap around in p - d
    d = np.asarray(severe).reshape(-1, 2)
    out = np.full(len(p), np.inf)
    if len(d) == 0:
        return out
    step = max(1, _CHUNK_PAIRS // len(d))
    for a in range(0, len(p), step):
        diff = p[a:a + step, None, :] - d[None, :, :]
        out[a:a + step] = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff).min(axis=1))
    return out


def priority(emotion: np.ndarray, since_s: np.ndarray, is_immobile: np.ndarray, dist_severe: np.ndarray,
             cfg: PriorityConfig) -> np.ndarray:
    """(S,) priority in [0, 1] from emotion scores (S, 7), seconds since last seen, the :func:`immobile`
    mask and the :func:`nearest_severe` distance. Negative or NaN ``since_s`` counts as 0 (just seen), NaN
    distance as no severe damage known."""
    # float64 turns a database's NULL (None) into NaN; nan_to_num's NaN is 0 (since) and its inf a
    # finite 1.8e308 (distance), whose exp(-d) is the 0 of no damage known
    since = np.clip(np.nan_to_num(np.asarray(since_s, np.float64)), 0.0, None)
    d = np.nan_to_num(np.asarray(dist_severe, np.float64), nan=np.inf)
    score = (cfg.w_emotion * distress(emotion)
             + cfg.w_stale * -np.expm1(-since / cfg.stale_scale_s)
             + cfg.w_immobile * np.asarray(is_immobile, bool)
             + cfg.w_damage * np.exp(-np.maximum(d, 0.0) / cfg.damage_scale_cells))
    # every term is >= 0; the weights may sum to 1 + 1e-6 (the config's tolerance): cap at 1
    return np.minimum(score, 1.0)


def terms(emotion: np.ndarray | None, since_s: float, is_immobile: bool, dist_severe: float,
          cfg: PriorityConfig) -> dict[str, float]:
    """One survivor's priority as its four weighted terms (what :func:`priority` sums, before the cap at 1):
    ``distress``, ``unseen`` (time since last seen), ``immobile`` and ``near_severe``, each rounded to 4
    decimals. ``emotion``: the 7 scores or None (unknown: neutral)."""
    e = np.full((1, 7), np.nan) if emotion is None else np.asarray(emotion, np.float64).reshape(1, -1)
    since = max(0.0, float(np.nan_to_num(since_s)))
    d = float(np.nan_to_num(dist_severe, nan=np.inf))
    return {"distress": round(float(cfg.w_emotion * distress(e)[0]), 4),
            "unseen": round(float(cfg.w_stale * -np.expm1(-since / cfg.stale_scale_s)), 4),
            "immobile": round(float(cfg.w_immobile * bool(is_immobile)), 4),
            "near_severe": round(float(cfg.w_damage * np.exp(-max(d, 0.0) / cfg.damage_scale_cells)), 4)}


def smooth_emotion(old: np.ndarray | None, scores: np.ndarray, cfg: PriorityConfig) -> np.ndarray:
    """EMA of a survivor's emotion over reacquainted sightings: ``(1 - a) * old + a * scores``.

    The first scores replace an unknown emotion (``old`` None or a zero/NaN row) outright, rather than being
    dragged towards a made-up prior; unknown new scores keep the old emotion.
    """
    s = _emotions(scores)
    o = _emotions(old, len(s))
    a = cfg.emotion_smoothing
    ok_o, ok_s = _known(o), _known(s)
    out = np.where(ok_o[:, None], o, s)
    both = ok_o & ok_s
    out[both] = (1.0 - a) * o[both] + a * s[both]
    return out


def dominant(emotion: np.ndarray) -> np.ndarray:
    """(S, 7) -> (S,) name of the strongest emotion, ``"unknown"`` for unknown rows."""
    e = _emotions(emotion)
    names = np.array([*EMOTIONS, "unknown"])
    idx = np.where(_known(e), np.argmax(e, axis=1), len(EMOTIONS))  # a row with a NaN is not known
    return names[idx]


def alerts_due(priority: np.ndarray, cfg: PriorityConfig) -> np.ndarray:
    """(S,) bool: the priority reached ``alert_threshold``."""
    return np.asarray(priority, np.float64) >= cfg.alert_threshold
