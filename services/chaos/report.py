"""The fault-injection harness's report: what a faulted mission lost against a fault-free one.

``dreus chaos`` runs a mission while a schedule of faults is applied, and the same seed again with
none, and hands each run here as a plain, JSON-ready *run record* (see :func:`check_record` for its
keys). Operators read the report to decide whether the swarm is safe to fly on a bad day (did any
write get lost, did every service come back, how long did it take); researchers read it to see what
each kind of fault cost in coverage and survivors found. Everything is a pure function of the two
records, so a report can be redrawn from ``report.json`` alone.

Files (:func:`write_report`): ``report.json`` (both records and :func:`comparison`), ``report.md``
(verdict, invariants, faulted vs fault-free, write loss, restarts, fault schedule, the figure) and
``report.png`` (coverage at each episode's end and survivors in the database over time, fault
windows shaded, restarts marked). Without a baseline every figure that needs one reads "n/a".

One naming quirk of the record: ``episodes`` is the list of per-episode results (the world's coverage
is per episode, so each point carries its own ``t``); the number of episodes completed is its length.
A runner that also wants to say how many were planned puts that in ``episodes_planned`` (optional).
"""

from __future__ import annotations

import json
import textwrap
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rich.markup import escape
from rich.table import Table

from services.common import tables
from services.common.tables import md_table

NA = "n/a"
FIG_SIZE_IN, FIG_DPI = (12.0, 7.0), 100  # 1200 x 700 px: readable embedded in markdown and full screen
RUN_COLOR, BASE_COLOR, RESTART_COLOR = "tab:blue", "0.45", "crimson"
FAULT_COLORS = ("tab:orange", "tab:purple", "tab:green", "tab:brown", "tab:pink", "tab:olive", "tab:cyan",
                "tab:red")

_NUM = "number"
_INT = "int"
_STR = "str"
_BOOL = "bool"
_LIST = "list"
_DICT = "dict"
_ANY = "any"
_OPT_NUM = "number or null"
_OPT_INT = "int or null"

TOP_KEYS: dict[str, str] = {
    "profile": _STR, "scenario": _STR, "seed": _INT, "uavs": _INT, "episodes": _LIST, "time_scale": _NUM,
    "wall_s": _NUM, "returncode": _INT, "faults": _LIST, "samples": _LIST, "restarts": _LIST,
    "writes": _DICT, "rounds": _DICT, "invariants": _LIST,
}
ITEM_KEYS: dict[str, dict[str, str]] = {
    "faults": {"kind": _STR, "label": _STR, "start_s": _NUM, "end_s": _NUM},
    "samples": {"t": _NUM, "survivors": _NUM, "sightings": _NUM, "cells": _NUM},
    "episodes": {"episode": _INT, "t": _NUM, "tick": _INT, "coverage_pct": _NUM, "survivors_found_pct": _NUM,
                 "collisions": _NUM, "reward": _NUM, "late_actions": _NUM, "uavs_alive": _NUM},
    "restarts": {"service": _STR, "kind": _STR, "at_s": _NUM, "back_s": _OPT_NUM},
    "invariants": {"name": _STR, "ok": _BOOL, "value": _ANY, "detail": _STR},
}
WRITE_KEYS = ("produced", "committed", "lost", "duplicates")
# (key in comparison()["metrics"], row label, decimals shown)
METRICS: tuple[tuple[str, str, int], ...] = (
    ("coverage_pct", "coverage % (last episode)", 1),
    ("survivors_found_pct", "survivors found % (last episode)", 1),
    ("survivors_in_db", "survivors in the database", 0),
    ("sightings", "sightings in the database", 0),
    ("collisions", "collisions (all episodes)", 0),
    ("late_actions", "late actions (all episodes)", 0),
    ("uavs_alive", "UAVs alive (last episode)", 0),
    ("federated_rounds", "federated rounds", 0),
    ("wall_s", "wall time (s)", 1),
)


# ---------------------------------------------------------------------------------------------- record


def _type_ok(value: Any, kind: str) -> bool:
    if kind == _ANY:
        return True
    if kind in (_OPT_NUM, _OPT_INT) and value is None:
        return True
    if kind in (_NUM, _OPT_NUM):  # bool is an int to Python, never a measurement to us
        return isinstance(value, int | float) and not isinstance(value, bool)
    if kind in (_INT, _OPT_INT):
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, {_STR: str, _BOOL: bool, _LIST: list, _DICT: dict}[kind])


def _check_keys(obj: dict, keys: dict[str, str], where: str) -> None:
    for key, kind in keys.items():
        path = f"{where}{key}"
        if key not in obj:
            raise ValueError(f"run record: missing key '{path}'")
        if not _type_ok(obj[key], kind):
            raise ValueError(f"run record: '{path}' must be {kind}, got {type(obj[key]).__name__} {obj[key]!r:.60}")


def check_record(run: dict) -> None:
    """Raise ValueError naming the first missing or ill-typed key of a run record.

    The runner calls this before writing, so a broken record fails loudly at the end of a long run
    with the key to fix, instead of as a KeyError deep in the plotting code (or, worse, a report with
    a silently wrong number). Extra keys are allowed: a newer runner may say more than this reads.
    """
    if not isinstance(run, dict):
        raise ValueError(f"run record: must be a dict, got {type(run).__name__}")
    _check_keys(run, TOP_KEYS, "")
    for list_key, keys in ITEM_KEYS.items():
        for i, item in enumerate(run[list_key]):
            if not isinstance(item, dict):
                raise ValueError(f"run record: '{list_key}[{i}]' must be dict, got {type(item).__name__}")
            _check_keys(item, keys, f"{list_key}[{i}].")
    for kind, counts in run["writes"].items():
        if not isinstance(counts, dict):
            raise ValueError(f"run record: 'writes.{kind}' must be dict, got {type(counts).__name__}")
        _check_keys(counts, dict.fromkeys(WRITE_KEYS, _INT), f"writes.{kind}.")
    _check_keys(run["rounds"], dict.fromkeys(run["rounds"], _OPT_INT), "rounds.")
    if "episodes_planned" in run and not _type_ok(run["episodes_planned"], _INT):
        raise ValueError(f"run record: 'episodes_planned' must be int, got {type(run['episodes_planned']).__name__}")


# ------------------------------------------------------------------------------------------ comparison


def _diff(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else round(a - b, 6)


def _last(items: list[dict], key: str, order: str) -> float | None:
    return max(items, key=lambda r: r[order])[key] if items else None


def _pct(part: float, whole: float) -> float | None:
    return round(100.0 * part / whole, 6) if whole else None


def headline(run: dict) -> dict[str, float | None]:
    """One run's headline figures (None where the record has nothing to say).

    Coverage, survivors found and UAVs alive are the last episode's, since the world resets each
    episode; collisions and late actions add up over episodes, since each is a count of bad events.
    Sightings in the database prefer the runner's committed count (read once the mission ended) to
    the last poll, which can miss the tail.
    """
    eps, samples = run["episodes"], run["samples"]
    sightings = run["writes"].get("sightings", {}).get("committed")
    if sightings is None:
        sightings = _last(samples, "sightings", "t")
    return {
        "coverage_pct": _last(eps, "coverage_pct", "t"),
        "survivors_found_pct": _last(eps, "survivors_found_pct", "t"),
        "survivors_in_db": _last(samples, "survivors", "t"),
        "sightings": sightings,
        "collisions": sum(e["collisions"] for e in eps) if eps else None,
        "late_actions": sum(e["late_actions"] for e in eps) if eps else None,
        "uavs_alive": _last(eps, "uavs_alive", "t"),
        "federated_rounds": run["rounds"].get("at_end"),
        "wall_s": run["wall_s"],
    }


def loss_pct(run: dict) -> dict[str, float | None]:
    """Lost / produced * 100 per write kind (None where nothing was produced: no rate to speak of)."""
    return {kind: _pct(w["lost"], w["produced"]) for kind, w in run["writes"].items()}


def recovery(run: dict) -> dict[str, Any]:
    """How fast restarted services came back: max and mean over those that did, and who never did.

    A service that never came back has no recovery time; folding it in as infinity would hide the
    figures of the others, so it is listed by name instead (and counts as the worst news of all).
    """
    back = [r["back_s"] for r in run["restarts"] if r["back_s"] is not None]
    return {"restarts": len(run["restarts"]), "back": len(back),
            "never_back": [r["service"] for r in run["restarts"] if r["back_s"] is None],
            "max_s": max(back) if back else None,
            "mean_s": round(sum(back) / len(back), 6) if back else None}


def _episode_spans(eps: list[dict]) -> list[tuple[dict, float, float]]:
    """Each episode with the interval it ran in: from the previous episode's end (or 0) to its own."""
    out, t0 = [], 0.0
    for e in sorted(eps, key=lambda e: e["t"]):
        out.append((e, t0, e["t"]))
        t0 = e["t"]
    return out


def by_fault_kind(run: dict, baseline: dict | None) -> dict[str, dict[str, Any]]:
    """What each kind of fault cost: the episodes its windows overlapped, against the same episodes fault-free.

    The cost of a kind is the mean over those episodes of (faulted - fault-free) coverage and
    survivors found, matched by episode number (same seed, so the same world). An episode hit by two
    kinds counts towards both: with one run per profile the two cannot be told apart, and saying so
    ("episodes" lists them) is more honest than splitting the cost by a guess.
    """
    base_eps = {e["episode"]: e for e in (baseline or {}).get("episodes", [])}
    spans = _episode_spans(run["episodes"])
    out: dict[str, dict[str, Any]] = {}
    for f in run["faults"]:
        k = out.setdefault(f["kind"], {"windows": 0, "seconds": 0.0, "episodes": []})
        k["windows"] += 1
        k["seconds"] = round(k["seconds"] + max(f["end_s"] - f["start_s"], 0.0), 6)
        for e, t0, t1 in spans:
            if f["start_s"] < t1 and f["end_s"] > t0 and e["episode"] not in k["episodes"]:
                k["episodes"].append(e["episode"])
    by_ep = {e["episode"]: e for e in run["episodes"]}
    for k in out.values():
        k["episodes"].sort()
        for key in ("coverage_pct", "survivors_found_pct"):
            d = [by_ep[i][key] - base_eps[i][key] for i in k["episodes"] if i in base_eps]
            k[f"{key}_diff"] = round(sum(d) / len(d), 6) if d else None
    return out


def comparison(run: dict, baseline: dict | None) -> dict:
    """The report's figures: headline numbers of both runs and their difference, write loss,
    recovery, the cost of each fault kind, and whether every invariant held.

    ``metrics[name]`` is ``{"run", "baseline", "diff"}`` with ``diff = run - baseline`` (None without
    a baseline or where either side has no value), so a negative coverage diff is coverage the faults
    cost. ``loss_pct`` / ``baseline_loss_pct`` map write kind to lost / produced * 100; a fault-free
    run that loses writes means the harness itself is broken, which is why it is reported too.
    """
    mine, theirs = headline(run), headline(baseline) if baseline is not None else {}
    failed = [i["name"] for i in run["invariants"] if not i["ok"]]
    return {
        "profile": run["profile"],
        "baseline_profile": baseline["profile"] if baseline is not None else None,
        "metrics": {k: {"run": v, "baseline": theirs.get(k), "diff": _diff(v, theirs.get(k))} for k, v in mine.items()},
        "loss_pct": loss_pct(run),
        "baseline_loss_pct": loss_pct(baseline) if baseline is not None else None,
        "recovery": recovery(run),
        "by_fault_kind": by_fault_kind(run, baseline),
        "invariants_ok": not failed,
        "invariants_failed": failed,
        "invariants_checked": len(run["invariants"]),
        "mission_completed": run["returncode"] == 0,
    }


def verdict(cmp: dict, returncode: int = 0) -> str:
    """The one line an operator reads first: did every invariant hold, and did the mission finish."""
    n, failed = cmp["invariants_checked"], cmp["invariants_failed"]
    if n == 0:
        text = "no invariants were checked"
    elif not failed:
        text = f"all invariants hold ({n} checked)"
    else:
        text = f"{len(failed)} of {n} invariants failed: " + ", ".join(failed)
    if not cmp["mission_completed"]:
        text += f"; the mission did not complete (dreus up exited {returncode})"
    return text


# -------------------------------------------------------------------------------------------- formats


def fmt(value: Any, decimals: int = 1, signed: bool = False) -> str:
    """A number for a table: fixed decimals, "+" on differences, "n/a" for nothing."""
    return tables.fmt(value, decimals, signed, missing=NA, thousands=False)


def _episodes_text(run: dict) -> str:
    n = len(run["episodes"])
    planned = run.get("episodes_planned")
    return f"{n} of {planned}" if planned is not None and planned != n else f"{n}"


def _title(run: dict) -> str:
    return (f"profile {run['profile']}, scenario {run['scenario']}, seed {run['seed']}, {run['uavs']} UAVs, "
            f"{_episodes_text(run)} episodes, time scale {run['time_scale']:g}x")


def _rows(cmp: dict) -> list[tuple[str, str, str, str]]:
    """(label, faulted, fault-free, difference) per headline metric, shared by markdown and console."""
    return [(label, fmt(m["run"], d), fmt(m["baseline"], d), fmt(m["diff"], d, signed=True))
            for key, label, d in METRICS for m in (cmp["metrics"][key],)]


def console_table(run: dict, baseline: dict | None) -> Table:
    """The same figures as the report, for the terminal at the end of ``dreus chaos``."""
    cmp = comparison(run, baseline)
    table = Table(title=f"chaos: {_title(run)}", caption=f"verdict: {verdict(cmp, run['returncode'])}")
    table.add_column("metric")
    table.add_column("faulted", justify="right")
    table.add_column("fault-free", justify="right")
    table.add_column("difference", justify="right")
    for row in _rows(cmp):
        table.add_row(*row)
    table.add_section()
    base_loss = cmp["baseline_loss_pct"] or {}
    for kind, pct in cmp["loss_pct"].items():
        table.add_row(f"{kind} lost %", fmt(pct, 2), fmt(base_loss.get(kind), 2),
                      fmt(_diff(pct, base_loss.get(kind)), 2, signed=True))
    rec = cmp["recovery"]
    table.add_row("restarts (back / all)", f"{rec['back']} / {rec['restarts']}", "", "")
    table.add_row("recovery max / mean (s)", f"{fmt(rec['max_s'], 2)} / {fmt(rec['mean_s'], 2)}", "", "")
    if rec["never_back"]:
        table.add_row("[red]never came back[/red]", ", ".join(rec["never_back"]), "", "")
    table.add_section()
    for inv in run["invariants"]:
        mark = "[green]PASS[/green]" if inv["ok"] else "[red]FAIL[/red]"
        table.add_row(f"invariant: {escape(inv['name'])} [dim]({escape(inv['detail'])})[/dim]",
                      f"{mark} {escape(fmt(inv['value'], 2))}", "", "")
    return table


def markdown(run: dict, baseline: dict | None, png_name: str = "report.png") -> str:
    """``report.md``: verdict first (what operators need), then the numbers behind it, then the figure."""
    cmp = comparison(run, baseline)
    ok = cmp["invariants_ok"] and cmp["invariants_checked"] > 0 and cmp["mission_completed"]
    out = [f"# Chaos report: {run['profile']}", "", _title(run) + ".", "",
           f"**Verdict: {'✅' if ok else '❌'} {verdict(cmp, run['returncode'])}**", ""]
    base_note = (f"fault-free baseline: profile `{baseline['profile']}`, seed {baseline['seed']}"
                 if baseline is not None else "no fault-free baseline: comparisons read n/a")
    out += [f"Faulted run: {run['wall_s']:.1f} s wall, dreus up exited {run['returncode']}; {base_note}.", ""]

    out += ["## Invariants", ""]
    if run["invariants"]:
        out += md_table(["invariant", "ok", "value", "detail"],
                         ([i["name"], "✅ PASS" if i["ok"] else "❌ FAIL", fmt(i["value"], 2), i["detail"]]
                          for i in run["invariants"]), right=[2])
    else:
        out.append("None were checked.")
    out += ["", "## Faulted vs fault-free", ""]
    out += md_table(["metric", "faulted", "fault-free", "difference"], _rows(cmp))

    out += ["", "## Write loss", ""]
    if run["writes"]:
        base_loss = cmp["baseline_loss_pct"] or {}
        out += md_table(["kind", *WRITE_KEYS, "lost %", "fault-free lost %"],
                         ([k, *(w[c] for c in WRITE_KEYS), fmt(cmp["loss_pct"][k], 2), fmt(base_loss.get(k), 2)]
                          for k, w in run["writes"].items()))
    else:
        out.append("No writes were counted.")

    rec = cmp["recovery"]
    out += ["", "## Restarts", ""]
    if run["restarts"]:
        out.append(f"{rec['back']} of {rec['restarts']} came back; recovery max {fmt(rec['max_s'], 2)} s, "
                   f"mean {fmt(rec['mean_s'], 2)} s"
                   + (f"; **never came back: {', '.join(rec['never_back'])}**" if rec["never_back"] else "") + ".")
        out.append("")
        out += md_table(["service", "kind", "at (s)", "back after (s)", "restarted"],
                         ([r["service"], r["kind"], fmt(r["at_s"], 1),
                           "never" if r["back_s"] is None else fmt(r["back_s"], 2), r.get("start", "")]
                          for r in run["restarts"]), right=[2, 3])
    else:
        out.append("No service was restarted.")

    out += ["", "## Fault schedule", ""]
    if run["faults"]:
        out += md_table(["kind", "label", "start (s)", "end (s)", "duration (s)"],
                         ([f["kind"], f["label"], fmt(f["start_s"], 1), fmt(f["end_s"], 1),
                           fmt(f["end_s"] - f["start_s"], 1)] for f in run["faults"]), right=[2, 3, 4])
        out += ["", "Cost by fault kind (mean over the episodes its windows overlapped, faulted - fault-free; "
                "an episode hit by several kinds counts for each):", ""]
        out += md_table(["kind", "windows", "faulted (s)", "episodes", "coverage Δ", "survivors found Δ"],
                         ([k, c["windows"], fmt(c["seconds"], 1), ", ".join(map(str, c["episodes"])) or "none",
                           fmt(c["coverage_pct_diff"], 1, signed=True),
                           fmt(c["survivors_found_pct_diff"], 1, signed=True)]
                          for k, c in cmp["by_fault_kind"].items()))
    else:
        out.append("No faults were applied.")

    if run["rounds"]:
        r = run["rounds"]
        out += ["", "## Federated rounds", "",
                ", ".join(f"{fmt(v, 0)} {k.replace('_', ' ')}" for k, v in r.items()) + "."]
    out += ["", "## Timeline", "", f"![coverage and survivors over time, faults shaded]({png_name})", ""]
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------ plot


def _fault_colors(runs: Iterable[dict]) -> dict[str, str]:
    kinds: list[str] = []
    for run in runs:
        kinds += [f["kind"] for f in run["faults"] if f["kind"] not in kinds]
    return {k: FAULT_COLORS[i % len(FAULT_COLORS)] for i, k in enumerate(kinds)}


def plot(run: dict, baseline: dict | None, path: Path) -> None:
    """``report.png``: coverage at each episode's end (top) and survivors in the database (bottom).

    Drawn on a bare ``Figure`` with the Agg canvas (no pyplot global state, as in
    ``services/db/coverage.py``), so the report can be written from any thread. The faulted run is
    solid, the baseline dashed grey; fault windows are shaded in both panels (one colour per kind,
    labelled in the legend), restarts are red dotted lines with the service named at the top.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=FIG_SIZE_IN, dpi=FIG_DPI)
    FigureCanvasAgg(fig)
    cov, surv = fig.subplots(2, 1, sharex=True)
    colors = _fault_colors([run])
    seen: set[str] = set()
    for f in run["faults"]:
        label = textwrap.fill(f"{f['kind']}: {f['label']}", 40)
        wide = f["end_s"] - f["start_s"] > 0.005 * max(run["wall_s"], 1.0)
        for ax in (cov, surv):
            # an instantaneous fault (a kill) has no width to shade: a broad faint line instead
            ax.axvspan(f["start_s"], f["end_s"], color=colors[f["kind"]], alpha=0.15 if wide else 0.35,
                       lw=0 if wide else 4, label=label if ax is cov and label not in seen else None)
        seen.add(label)
    for i, r in enumerate(run["restarts"]):
        for ax in (cov, surv):
            ax.axvline(r["at_s"], color=RESTART_COLOR, ls=":", lw=1.3,
                       label="restart (service named above)" if ax is cov and i == 0 else None)
        back = "never back" if r["back_s"] is None else f"back {r['back_s']:.1f} s"
        cov.annotate(f"{r['service']} ({r['kind']}, {back})", (r["at_s"], 1.0), xycoords=("data", "axes fraction"),
                     xytext=(4, -4), textcoords="offset points", rotation=90, ha="left", va="top", fontsize=7,
                     color=RESTART_COLOR, bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 1})
    series = [(run, f"faulted ({run['profile']})", RUN_COLOR, "-")]
    if baseline is not None:
        series.append((baseline, f"fault-free ({baseline['profile']})", BASE_COLOR, "--"))
    for rec, label, color, ls in series:
        eps = sorted(rec["episodes"], key=lambda e: e["t"])
        cov.plot([e["t"] for e in eps], [e["coverage_pct"] for e in eps], color=color, ls=ls, marker="o", ms=5,
                 lw=1.6, label=label)
        samples = sorted(rec["samples"], key=lambda s: s["t"])
        surv.plot([s["t"] for s in samples], [s["survivors"] for s in samples], color=color, ls=ls, lw=1.6,
                  drawstyle="steps-post", label=label)
    for ax, key, what in ((cov, "episodes", "no episode finished"), (surv, "samples", "no database samples")):
        if not any(rec[key] for rec, *_ in series):
            ax.text(0.5, 0.5, what, transform=ax.transAxes, ha="center", va="center", color="0.4")
    ends = [rec["wall_s"] for rec, *_ in series] + [f["end_s"] for f in run["faults"]]
    ends += [e["t"] for rec, *_ in series for e in rec["episodes"]]
    ends += [s["t"] for rec, *_ in series for s in rec["samples"]]
    surv.set_xlim(0, max([*ends, 1.0]) * 1.02)
    cov.set_ylim(0, 105)
    most = max([s["survivors"] for rec, *_ in series for s in rec["samples"]] + [1])
    surv.set_ylim(0, most * 1.08)
    surv.yaxis.set_major_locator(MaxNLocator(integer=True))  # survivors are people: no half ticks
    cov.set_ylabel("coverage % at episode end")
    surv.set_ylabel("survivors in the database")
    surv.set_xlabel("time since the run's start (s)")
    for ax in (cov, surv):
        ax.grid(alpha=0.3)
    cov.set_title(f"chaos {run['profile']}: {run['scenario']}, seed {run['seed']}, {run['uavs']} UAVs, "
                  f"time scale {run['time_scale']:g}x", fontsize=11)
    handles, labels = cov.get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper left", bbox_to_anchor=(0.755, 0.93), fontsize=8, frameon=False)
    fig.subplots_adjust(left=0.07, right=0.74, top=0.93, bottom=0.08, hspace=0.08)
    fig.savefig(path, dpi=FIG_DPI)


# ----------------------------------------------------------------------------------------------- files


def write_report(out: Path, run: dict, baseline: dict | None) -> dict[str, Path]:
    """Write ``report.json``, ``report.md`` and ``report.png`` under ``out``; return their paths.

    The JSON holds both records verbatim next to the comparison, so the report can be redrawn, or
    compared across profiles, without running the mission again.
    """
    check_record(run)
    if baseline is not None:
        check_record(baseline)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "report.json", "md": out / "report.md", "png": out / "report.png"}
    doc = {"run": run, "baseline": baseline, "comparison": comparison(run, baseline)}
    paths["json"].write_text(json.dumps(doc, indent=1))
    plot(run, baseline, paths["png"])
    paths["md"].write_text(markdown(run, baseline, paths["png"].name))
    return paths
