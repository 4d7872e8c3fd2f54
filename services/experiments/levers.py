"""``dreus experiment levers``: what each change to the paper's method buys, one change at a time.

The issue behind it: a learned swarm that beats greedy and lawnmower. The paper's method (DQN +
SRMB + FedAvg) stays the method; each lever is added to it and measured against the run it
changes (its *parent*) on the same held-out seeds, with greedy and lawnmower beside them. A lever
that does not help is reported as such. Levers so far:

- **altitude band**: the learners fly only between the two altitudes where the camera sees most
  (``survey_altitude`` and one above; greedy and lawnmower hold the first by design). Without it the
  learned swarm spreads over every altitude: it covers the area, but below the survey altitude its
  camera sees one cell instead of nine, so it finds fewer survivors than greedy;
- **no shield** beside the shielded run (the issue asks for it): the same band, learners free to
  pick a move their observation shows blocked;
- **the survey altitude only** (a band of one level): with two levels the swarm settled on the
  upper one, where the camera's chance of a detection is lower;
- **the look map** (``look_window``): the UAV also observes, around it, how likely a survivor in
  each cell is to have been missed by every camera look so far. The coverage window says where a
  UAV has been, not how well it saw: most survivors a swarm misses were looked at and missed, so
  finding more means looking again where the looks were few or far.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.env.config import load_scenario
from services.experiments import figures
from services.experiments.base import Context
from services.experiments.measure import margin_verdict, spread
from services.experiments.report import Claim, Report, Table, pm
from services.experiments.swarm import EVAL_HEADER, MEASURES, _eval_rows, _steps_text, _steps_to, ahead_claims
from services.uav.policies import survey_altitude


@dataclass(frozen=True)
class Lever:
    label: str
    parent: str | None  # the variant it changes ("" or None: the paper's method itself)
    dqn: dict = field(default_factory=dict)
    world: dict = field(default_factory=dict)


def kept(scenario: str) -> Lever:
    """The levers that stay in the recipe (``dreus experiment recipe``, the shipped models): the survey
    altitude only, the variant that found the most survivors."""
    z = survey_altitude(load_scenario(scenario))
    return Lever(f"+ altitude band {z}-{z} (the survey altitude only)", f"+ altitude band {z}-{z + 1}",
                 {"altitude_band": (z, z)})


#: the look map's window half-width: 7 x 7 cells, the footprint's 3 x 3 and two moves around it
LOOK_WINDOW = 3


def levers(scenario: str) -> list[Lever]:
    z = survey_altitude(load_scenario(scenario))
    band = {"altitude_band": (z, z + 1)}
    recipe = kept(scenario)
    side = 2 * LOOK_WINDOW + 1
    return [
        Lever("paper method (SRMB-FDRL)", None),
        Lever(f"+ altitude band {z}-{z + 1}", "paper method (SRMB-FDRL)", band),
        Lever(f"+ altitude band {z}-{z + 1}, no shield", f"+ altitude band {z}-{z + 1}", {**band, "shield": False}),
        recipe,
        Lever(f"+ look map {side}x{side}", recipe.label, recipe.dqn, {"look_window": LOOK_WINDOW}),
    ]


def _altitudes(eps: list[dict]) -> str:
    share = np.mean([e["altitude_share"] for e in eps], axis=0)
    top = np.argsort(share)[::-1][:3]
    return ", ".join(f"z{int(z)} {100 * share[z]:.0f} %" for z in sorted(top) if share[z] >= 0.01)


def experiment(ctx: Context) -> Report:
    n = ctx.scale.uavs[0]
    report = Report("levers", "What each lever added to the paper's method buys", "(none: ours, beyond the paper)",
                    ctx.scale.describe(), ctx.command)
    n_surv = max(1, load_scenario(ctx.scale.scenario, uavs=n).survivors)
    variants = levers(ctx.scale.scenario)
    evals: dict[str, list[dict]] = {}
    for lever in variants:
        for seed in range(ctx.scale.seeds):
            folder, _ = ctx.train(ctx.config(n, seed, world=lever.world, dqn=lever.dqn))
            evals.setdefault(lever.label, []).extend(ctx.evaluate(n, "dqn", folder / "resume.pt", world=lever.world))
    baselines = {name: ctx.evaluate(n, name) for name in ("greedy", "lawnmower")}
    rows = [[*_eval_rows(label, eps), _steps_text(_steps_to(eps, "coverage_per_step", 90)), _altitudes(eps)]
            for label, eps in {**evals, **baselines}.items()]
    report.tables.append(Table("levers", f"{n} UAVs, held-out seeds (epsilon 0): each lever, then the baselines",
                               [*EVAL_HEADER, "mean steps to 90 % covered", "altitudes flown (top 3)"], rows))
    for lever in variants[1:]:
        mine, parent = evals[lever.label], evals[lever.parent]
        verdicts = []
        for label, get, higher in MEASURES:
            a, b = get(mine, n_surv), get(parent, n_surv)
            verdicts.append(f"{label}: {margin_verdict(a, b) if higher else margin_verdict(b, a)}")
        coll = [e["collisions"] for e in mine], [e["collisions"] for e in parent]
        verdicts.append(f"fewer collisions: {margin_verdict(coll[1], coll[0])}")
        found = [e["survivors_found_pct"] for e in mine], [e["survivors_found_pct"] for e in parent]
        report.claims.append(Claim(f"{lever.label} finds more survivors than {lever.parent}",
                                   f"{pm(spread(found[0]))} vs {pm(spread(found[1]))} %; " + "; ".join(verdicts),
                                   margin_verdict(*found)))
    best = max(evals, key=lambda k: np.mean([e["survivors_found_pct"] for e in evals[k]]))
    report.claims.extend(ahead_claims(evals[best], baselines, n, n_surv, best))
    fig, axes = figures.figure(2)
    for j, (label, eps) in enumerate({**evals, **baselines}.items()):
        found = np.mean([np.asarray(e["found_per_step"]) / n_surv * 100 for e in eps], axis=0)
        axes[0].plot(np.arange(1, len(found) + 1), found, color=f"C{j}", label=label)
        share = np.mean([e["altitude_share"] for e in eps], axis=0)
        axes[1].plot(np.arange(len(share)), 100 * share, "o-", color=f"C{j}", label=label)
    axes[0].set(xlabel="step", ylabel="survivors found (%)", title=f"{n} UAVs, mean of held-out episodes")
    axes[1].set(xlabel="altitude (cubes)", ylabel="UAV-steps at that altitude (%)", title="where they fly")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    report.figures.append(figures.save(fig, ctx.out / "levers.png"))
    report.data["evaluations"] = {k: [{f: e[f] for f in ("seed", "coverage_pct", "survivors_found_pct", "collisions",
                                                          "steps_to_90", "altitude_share")} for e in eps]
                                  for k, eps in {**evals, **baselines}.items()}
    report.notes.append("Scale: each lever is one run of a fifth of the paper's 1000 episodes on one seed, so that "
                        "it fits in about 40 minutes here; a verdict is against the spread over the 5 held-out "
                        "episodes. The paper method at 1000 episodes is in the `baselines` report.")
    report.notes.append("A lever measured and not kept: the survivor reward r_s x 4 (40, with RPR 8 so that a "
                        "collision still costs 5), 50 UAVs, seed 0, evaluated at episode 100 on the same held-out "
                        "seeds: coverage 58.1 ± 1.2 % and found 53.8 ± 0.8 % against the paper method's 58.5 ± 1.2 "
                        "and 57.0 ± 4.2 % at the same episode; the swarm still flew every altitude (24 % at z 9). "
                        "A richer reward for survivors does not teach the altitude trade-off within 100 episodes.")
    return report
