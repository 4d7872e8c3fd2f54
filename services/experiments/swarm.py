"""Swarm-size experiments (the paper's Fig. 9 and Fig. 12) and the comparison with baselines.

``detection`` and ``coverage`` train the same runs (SRMB-FDRL, FedAvg K 6, one run per swarm size
and seed), so whichever runs second reuses the first one's runs. Both then evaluate each final
swarm at epsilon 0 on held-out seeds beside a random swarm (each UAV flying its own network from the
run's ``resume.pt``, as the swarm last flew; the global model alone, every UAV the same network, is
shown beside it), which is what the issue's headline
asks: at least 97 % coverage and 90 % of survivors in an episode, with fewer collisions than random.
``baselines`` (ours, beyond the paper) flies the largest trained swarm against random, greedy and
lawnmower on the same seeds and counts the steps each needs to find 90 % of the survivors.
"""

from __future__ import annotations

import numpy as np

from services.experiments import figures
from services.experiments.base import Context
from services.experiments.measure import chain_verdict, column, first_reaching, margin_verdict, spread, tail_mean
from services.experiments.report import Claim, Report, Table, fmt, pm
from services.experiments.runs import read_traces

PAPER_FOUND = {50: 60.0, 100: 70.0, 150: 90.0}  # % of survivors detected by episode 1000 (Fig. 9a)
PAPER_FLOORS = {("survivors_found_pct", 150)}  # "surpassing 90 %": a floor, not a value to match
PAPER_COVERAGE = {50: 65.0, 100: 92.0, 150: 97.0}  # % area covered by episode 1000 (Fig. 12a)
BASELINES = ("random", "greedy", "lawnmower")


def _size_runs(ctx: Context) -> dict[int, list[tuple]]:
    """Per swarm size: (folder, rows) of each seed's run."""
    return {n: [ctx.train(ctx.config(n, seed, trace=True)) for seed in range(ctx.scale.seeds)] for n in ctx.scale.uavs}


def _eval_final(ctx: Context, runs: dict[int, list[tuple]]) -> dict[int, list[dict]]:
    """Epsilon-0 episodes of every size's seed-0 swarm, each UAV with its own network."""
    return {n: ctx.evaluate(n, "dqn", seeds[0][0] / "resume.pt") for n, seeds in runs.items()}


def _size_curves(ctx: Context, ax, runs: dict, key: str, ylabel: str, title: str) -> None:
    """One training curve per swarm size (Fig. 9a, Fig. 12a)."""
    series = {f"{n} UAVs": [column(r, key) for _, r in seeds] for n, seeds in runs.items()}
    figures.curves(ax, series, max(1, ctx.scale.tail // 5), ylabel)
    ax.set_title(title)


def _eval_rows(name: str, episodes: list[dict]) -> list:
    cov = spread([e["coverage_pct"] for e in episodes])
    found = spread([e["survivors_found_pct"] for e in episodes])
    coll = spread([e["collisions"] for e in episodes])
    steps = [e["steps_to_90"] for e in episodes]
    reached = [s for s in steps if s is not None]
    return [
        name,
        pm(cov),
        pm(found),
        pm(coll, 0),
        f"{len(reached)}/{len(steps)}",
        fmt(float(np.mean(reached)), 0) if reached else "never",
    ]


EVAL_HEADER = [
    "policy",
    "coverage %",
    "survivors found %",
    "collisions",
    "episodes reaching 90 % found",
    "mean steps to 90 % found",
]


def _headline_claim(ctx: Context, learned: list[dict], random: list[dict], n: int) -> Claim:
    cov = spread([e["coverage_pct"] for e in learned])
    found = spread([e["survivors_found_pct"] for e in learned])
    coll, coll_r = spread([e["collisions"] for e in learned]), spread([e["collisions"] for e in random])
    ok = cov["mean"] >= 97 and found["mean"] >= 90 and coll["mean"] < coll_r["mean"]
    near = cov["mean"] >= 90 or found["mean"] >= 85
    return Claim(
        f"{n} UAVs after training: >= 97 % coverage and >= 90 % of survivors, fewer collisions "
        "than random (ours: the headline target)",
        f"epsilon 0, {len(learned)} held-out episodes: coverage {pm(cov)} %, found {pm(found)} %, "
        f"collisions {pm(coll, 0)} vs random {pm(coll_r, 0)}",
        "agrees" if ok else "partly" if near else "differs",
    )


def _per_size_table(ctx: Context, runs: dict, key: str, paper: dict[int, float], name: str, title: str) -> Table:
    rows = []
    for n, seeds in runs.items():
        tails = [tail_mean(r, key, ctx.scale.tail) for _, r in seeds]
        firsts = [first_reaching(column(r, key), 90.0) for _, r in seeds]
        reached = [f + 1 for f in firsts if f is not None]
        rows.append(
            [
                n,
                ctx.scale.episodes_for(n),
                pm(spread(tails)),
                pm(spread([float(np.nanmax(column(r, key))) for _, r in seeds])),
                fmt(int(np.mean(reached))) if reached else "never",
                fmt(paper.get(n)) if n in paper else "-",
            ]
        )
    return Table(
        name,
        title,
        [
            "UAVs",
            "episodes",
            f"mean of the last {ctx.scale.tail} episodes (%)",
            "best episode (%)",
            "first episode at 90 %",
            "paper at episode 1000 (%)",
        ],
        rows,
    )


def _speed_claim(evals: dict[int, list[dict]], what: str = "found", survivors: int = 1) -> Claim:
    """Larger swarms reach 90 % (of the survivors found, or of the area covered) in fewer steps."""
    key = "coverage_per_step" if what == "covered" else "found_per_step"
    per = {n: _steps_to(eps, key, 90, survivors) for n, eps in sorted(evals.items())}
    # fewer steps is better: the smaller swarm's steps must exceed the larger's by more than the spread
    return Claim(
        f"larger swarms reach 90 % {what} sooner (the paper: faster learning and detection)",
        f"steps to 90 % {what} at epsilon 0: "
        + ", ".join(f"{n} UAVs {_steps_text(v)}" for n, v in per.items()),
        chain_verdict(list(per.values())),
    )


def _size_claims(runs: dict, key: str, paper: dict[int, float], tail: int, what: str) -> list[Claim]:
    """Larger swarms do more (compared over the episodes every size trained), and each size against
    the paper's value at episode 1000 (a size trained fewer episodes can only agree by reaching it)."""
    common = min(len(r) for seeds in runs.values() for _, r in seeds)
    ours = {n: float(np.mean([tail_mean(r, key, tail) for _, r in seeds])) for n, seeds in runs.items()}
    trained = {n: min(len(r) for _, r in seeds) for n, seeds in runs.items()}
    claims = []
    sizes = sorted(ours)
    if len(sizes) > 1 and min(ours.values()) >= 95:
        claims.append(
            Claim(
                "the swarm-size effect shows in the final percentages",
                f"every size ends at {min(ours.values()):.1f} % or more: on this world the percentages "
                "saturate, and the size effect shows in speed instead (next claims)",
                "differs",
            )
        )
    if len(sizes) > 1:
        # samples: per seed where there are several, else the tail episodes of the one run
        def samples(n: int) -> list[float]:
            seeds = runs[n]
            if len(seeds) > 1:
                return [tail_mean(r[:common], key, tail) for _, r in seeds]
            return list(column(seeds[0][1][:common], key)[-tail:])

        claims.append(
            Claim(
                f"larger swarms: more {what}",
                f"episodes {max(1, common - tail + 1)}-{common}: "
                + ", ".join(f"{n} UAVs {pm(spread(samples(n)))} %" for n in sizes),
                chain_verdict([samples(n) for n in reversed(sizes)]),
            )
        )
    for n in sizes:
        if n in paper:
            gap = ours[n] - paper[n]
            floor = (key, n) in PAPER_FLOORS
            verdict = "agrees" if abs(gap) <= 5 or (floor and gap >= 0) else "differs"
            if trained[n] < 1000 and verdict == "differs" and gap < 0:
                verdict = "not comparable"  # fewer episodes than the paper, and not there yet
            claims.append(
                Claim(
                    f"{n} UAVs: {what} {'over' if floor else 'about'} {paper[n]:.0f} % by episode 1000",
                    f"{ours[n]:.1f} % (last {tail} of {trained[n]} training episodes, epsilon 0.05)",
                    verdict,
                )
            )
    return claims


def detection(ctx: Context) -> Report:
    runs = _size_runs(ctx)
    evals = _eval_final(ctx, runs)
    largest = max(ctx.scale.uavs)
    random = ctx.evaluate(largest, "random")
    shared = ctx.evaluate(largest, "dqn", runs[largest][0][0] / "model.pt")
    fig, (a, b) = figures.figure(2)
    _size_curves(
        ctx,
        a,
        runs,
        "survivors_found_pct",
        "unique survivors detected (%)",
        "(a) survivors detected per episode (training)",
    )
    traces = read_traces(runs[largest][0][0])
    step_rows = []
    for ep, tr in sorted(traces.items()):
        b.plot(np.arange(1, len(tr["found"]) + 1), tr["found"], label=f"episode {ep + 1}")
        per_step = np.asarray(tr["detections_per_step"], float)
        step_rows.append(
            [
                ep + 1,
                tr["found"][-1],
                fmt(per_step.mean(), 2),
                int(per_step.max()),
                first_reaching(np.asarray(tr["found"]) / max(1, _survivors(ctx)), 0.9),
            ]
        )
    b.set_xlabel("step")
    b.set_ylabel("survivors found so far")
    b.set_title(f"(b) {largest} UAVs: survivors found during an episode")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    png = figures.save(fig, ctx.out / "detection.png")
    report = Report(
        "detection", "Survivor detection vs swarm size", "Fig. 9", ctx.scale.describe(), ctx.command, figures=[png]
    )
    report.tables.append(
        _per_size_table(
            ctx,
            runs,
            "survivors_found_pct",
            PAPER_FOUND,
            "training_found",
            "Survivors detected during training (epsilon-greedy)",
        )
    )
    report.tables.append(
        Table(
            "episode_steps",
            f"{largest} UAVs: traced training episodes",
            [
                "episode",
                "survivors found at the last step",
                "detections per step (mean)",
                "detections per step (max)",
                "step at 90 % found",
            ],
            [[r[0], r[1], r[2], r[3], "never" if r[4] is None else r[4] + 1] for r in step_rows],
        )
    )
    report.tables.append(
        Table(
            "evaluation",
            "Final swarms at epsilon 0 on held-out seeds (each UAV its own network; then every UAV the global model)",
            EVAL_HEADER,
            [_eval_rows(f"SRMB-FDRL, {n} UAVs", e) for n, e in evals.items()]
            + [_eval_rows(f"SRMB-FDRL global model, {largest} UAVs", shared)]
            + [_eval_rows(f"random, {largest} UAVs", random)],
        )
    )
    report.claims = _size_claims(runs, "survivors_found_pct", PAPER_FOUND, ctx.scale.tail, "survivors detected")
    if len(evals) > 1:
        report.claims.append(_speed_claim(evals, "found", _survivors(ctx)))
    report.claims.append(_headline_claim(ctx, evals[largest], random, largest))
    if len(step_rows) >= 2:
        report.claims.append(
            Claim(
                "detection improves from episode 1 to the middle and end of training (Fig. 9b)",
                ", ".join(f"episode {r[0]}: {r[1]} found" for r in step_rows),
                "agrees" if step_rows[-1][1] >= step_rows[0][1] else "differs",
            )
        )
    return report


def _survivors(ctx: Context) -> int:
    from services.env.config import load_scenario

    return load_scenario(ctx.scale.scenario).survivors


def coverage(ctx: Context) -> Report:
    runs = _size_runs(ctx)
    evals = _eval_final(ctx, runs)
    largest = max(ctx.scale.uavs)
    others = {name: ctx.evaluate(largest, name) for name in BASELINES}
    fig, (a, b) = figures.figure(2)
    _size_curves(ctx, a, runs, "coverage_pct", "area covered (%)", "(a) coverage per episode (training)")
    groups = {f"SRMB-FDRL {n} UAVs": np.concatenate([e["unique_cells_per_uav"] for e in ep]) for n, ep in evals.items()}
    groups.update(
        {
            f"{name} {largest} UAVs": np.concatenate([e["unique_cells_per_uav"] for e in ep])
            for name, ep in others.items()
        }
    )
    figures.kdes(b, groups, "unique ground cells flown over per UAV in an episode")
    b.set_title("(b) unique cell visits (epsilon 0, held-out seeds)")
    png = figures.save(fig, ctx.out / "coverage.png")
    report = Report(
        "coverage", "Area coverage vs swarm size", "Fig. 12", ctx.scale.describe(), ctx.command, figures=[png]
    )
    report.tables.append(
        _per_size_table(
            ctx, runs, "coverage_pct", PAPER_COVERAGE, "training_coverage", "Coverage during training (epsilon-greedy)"
        )
    )
    report.tables.append(
        Table(
            "evaluation",
            "Final swarms (each UAV its own network) and baselines at epsilon 0 on held-out seeds",
            EVAL_HEADER + ["mean steps to 90 % covered", "unique cells per UAV"],
            [
                _eval_rows(f"SRMB-FDRL, {n} UAVs", e) + [_steps_text(_steps_to(e, "coverage_per_step", 90)),
                                                         pm(spread(groups[f"SRMB-FDRL {n} UAVs"]))]
                for n, e in evals.items()
            ]
            + [
                _eval_rows(f"{name}, {largest} UAVs", e) + [_steps_text(_steps_to(e, "coverage_per_step", 90)),
                                                           pm(spread(groups[f"{name} {largest} UAVs"]))]
                for name, e in others.items()
            ],
        )
    )
    report.claims = _size_claims(runs, "coverage_pct", PAPER_COVERAGE, ctx.scale.tail, "area covered")
    if len(evals) > 1:
        report.claims.append(_speed_claim(evals, "covered"))
    report.claims.append(_headline_claim(ctx, evals[largest], others["random"], largest))
    report.notes.append(
        "The paper's Fig. 12(b) compares DRL, FDRL and SRMB-FDRL; that comparison of unique cell "
        "visits per method is in the `improved` report. Here the KDE compares swarm sizes and "
        "the baselines."
    )
    return report


def _steps_to(eps: list[dict], key: str, level: float, survivors: int = 1) -> list[float]:
    """Per episode: the first step at which the area covered (``coverage_per_step``) or the share of the
    ``survivors`` found (``found_per_step``) reaches ``level`` %, inf when it never does."""
    from services.experiments.calibrate import steps_to

    out = []
    for e in eps:
        series = e[key] if key == "coverage_per_step" else np.asarray(e[key]) / max(1, survivors) * 100
        s = steps_to(series, level)
        out.append(np.inf if s is None else float(s))
    return out


#: what "ahead of a baseline" means: (label, samples of an evaluation, True when higher is better)
MEASURES = (
    ("coverage %", lambda eps, n: [e["coverage_pct"] for e in eps], True),
    ("survivors found %", lambda eps, n: [e["survivors_found_pct"] for e in eps], True),
    ("steps to 90 % covered", lambda eps, n: _steps_to(eps, "coverage_per_step", 90), False),
    ("steps to 90 % found", lambda eps, n: _steps_to(eps, "found_per_step", 90, n), False),
)


def ahead_claims(learned: list[dict], policies: dict[str, list[dict]], n: int, n_surv: int,
                 who: str = "the learned swarm", rival: str = "") -> list[Claim]:
    """The issue's bar: ahead of greedy and of lawnmower on every measure of ``MEASURES`` (beyond the
    spread, same held-out seeds), and fewer collisions than lawnmower. ``rival`` is appended to the
    baselines' names (" + traffic shield": against the baselines given the same shield)."""
    claims = []
    for name in (f"greedy{rival}", f"lawnmower{rival}"):
        verdicts = []
        for label, get, higher in MEASURES:
            ours, theirs = get(learned, n_surv), get(policies[name], n_surv)
            verdicts.append((label, margin_verdict(ours, theirs) if higher else margin_verdict(theirs, ours)))
        ahead = [label for label, v in verdicts if v == "agrees"]
        claims.append(Claim(
            f"(ours, the bar for a learned swarm) with {n} UAVs {who} is ahead of {name} on coverage, "
            "survivors found and steps to 90 % of both",
            "ahead by more than the spread on " + (", ".join(ahead) if ahead else "none") + "; "
            + ", ".join(f"{label}: {v}" for label, v in verdicts if v != "agrees"),
            "agrees" if len(ahead) == len(verdicts) else "differs" if not ahead else "partly"))
    lawnmower = policies[f"lawnmower{rival}"]
    coll = [e["collisions"] for e in learned], [e["collisions"] for e in lawnmower]
    claims.append(Claim(f"(ours) with {n} UAVs {who} collides less than lawnmower{rival}",
                        f"{pm(spread(coll[0]), 0)} vs {pm(spread(coll[1]), 0)}", margin_verdict(coll[1], coll[0])))
    return claims


def baselines(ctx: Context) -> Report:
    """The trained swarm of every size against random, greedy and lawnmower on the same held-out seeds."""
    fig, axes = figures.figure(2)
    report = Report("baselines", "The trained swarm against non-learning baselines", "(none: ours, beyond the paper)",
                    ctx.scale.describe(), ctx.command)
    n_surv = max(1, _survivors(ctx))
    for size_i, n in enumerate(ctx.scale.uavs):
        folder, rows = ctx.train(ctx.config(n, 0, trace=True))
        policies = {"SRMB-FDRL swarm": ctx.evaluate(n, "dqn", folder / "resume.pt"),
                    "SRMB-FDRL global model": ctx.evaluate(n, "dqn", folder / "model.pt")}
        policies.update({name: ctx.evaluate(n, name) for name in BASELINES})
        for j, (name, eps) in enumerate(policies.items()):
            found = np.mean([np.asarray(e["found_per_step"]) / n_surv * 100 for e in eps], axis=0)
            cov = np.mean([e["coverage_per_step"] for e in eps], axis=0)
            style = ("-", "--", ":")[size_i % 3]
            label = f"{name}, {n} UAVs"
            axes[0].plot(np.arange(1, len(found) + 1), found, style, color=f"C{j}", label=label)
            axes[1].plot(np.arange(1, len(cov) + 1), cov, style, color=f"C{j}", label=label)
        rows_t = [[*_eval_rows(name, e), _steps_text(_steps_to(e, "coverage_per_step", 90))]
                  for name, e in policies.items()]
        report.tables.append(Table(f"evaluation_u{n}", f"{n} UAVs: same held-out seeds for every policy (epsilon 0)",
                                   [*EVAL_HEADER, "mean steps to 90 % covered"], rows_t))
        learned = policies["SRMB-FDRL swarm"]
        report.claims.extend(ahead_claims(learned, policies, n, n_surv))
        report.claims.append(_headline_claim(ctx, learned, policies["random"], n))
        report.data[f"training_episodes_u{n}"] = len(rows)
        report.data[f"evaluations_u{n}"] = {name: [{k: e[k] for k in ("seed", "coverage_pct", "survivors_found_pct",
                                                                       "collisions", "reward", "steps_to_90")}
                                                   for e in eps] for name, eps in policies.items()}
    axes[0].axhline(90, color="grey", linestyle=":", linewidth=1)
    for ax, label in zip(axes, ("survivors found (%)", "area covered (%)"), strict=True):
        ax.set_xlabel("step")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    axes[0].set_title(f"mean of {ctx.scale.eval_episodes} held-out episodes (line style: swarm size)")
    report.figures.append(figures.save(fig, ctx.out / "baselines.png"))
    return report


def _steps_text(values: list[float]) -> str:
    reached = [v for v in values if np.isfinite(v)]
    if not reached:
        return "never"
    tail = "" if len(reached) == len(values) else f" ({len(reached)}/{len(values)})"
    return fmt(float(np.mean(reached)), 0) + tail
