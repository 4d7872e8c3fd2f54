"""``dreus experiment clearance``: a wider cube and the clearance shield on the look-map swarm (ours,
beyond the paper).

Why: with the observation and traffic shields on, the look-map swarm still collides a little more
often than lawnmower, and every collision left is a debris strike (a drifting cube moving into the
cube a UAV has just entered). A UAV with the 3x3x3 cube sees only part of the neighbourhood of the
cube it moves into, so it cannot tell a risky move from a safe one. Two changes, measured one
after the other against the run before (the first at the first swarm size only; at the larger
sizes only the 5x5x5 swarm is trained, against the heuristics):

1. the 5x5x5 cube (``layers`` 2): the swarm sees every neighbour of every cube one move away, and
   other UAVs two cells off (whose camera footprints overlap its own);
2. the clearance shield at acting time on that swarm (``services.uav.clearance``), at each margin
   of ``MARGINS``: the risky moves are dropped where a safe one is within the margin of Q.

The heuristics are the looks report's (greedy reads the look map; both fly with the traffic
shield); their behaviour does not depend on the cube's size, so the baselines are the same.
"""

from __future__ import annotations

from services.env.config import load_scenario
from services.experiments import figures
from services.experiments.base import Context
from services.experiments.levers import LOOK_WINDOW, kept
from services.experiments.recipe import TRAFFIC, evaluation_tables
from services.experiments.report import Report
from services.experiments.swarm import ahead_claims
from services.experiments.traffic import covers_and_finds_more

LOOKS = {"look_window": LOOK_WINDOW}
WIDE = {**LOOKS, "layers": 2}
#: the clearance shield's margins (Q units: the swarm's Q is about 310), chosen on seeds 0-4, not the held-out
#: ones: the 5x5x5 swarm's global model (50 UAVs, traffic shield) covered / found / collided 78.8 / 88.1 % / 17.2 at
#: margin 0, 79.3 / 88.0 / 10.0 at 2, 78.4 / 87.4 / 8.8 at 5, 77.4 / 87.6 / 7.8 at 7, 75.9 / 86.9 / 8.0 at 10 and
#: 72.4 / 86.8 / 3.4 at 20 (lawnmower + shield 71.0 / 75.2 / 17.4, greedy + shield 74.6 / 90.3 / 16.0)
MARGINS = (2.0, 5.0)
PARENT, CHILD = "look map (3x3x3 cube)", "look map + 5x5x5 cube"


def clearance(ctx: Context) -> Report:
    dqn = {**kept(ctx.scale.scenario).dqn, "traffic": True}
    report = Report("clearance", "A wider cube and the clearance shield: fewer debris strikes",
                    "(none: ours, beyond the paper)", ctx.scale.describe(), ctx.command)
    fig, axes = figures.figure(2)
    for size_i, n in enumerate(ctx.scale.uavs):
        n_surv = max(1, load_scenario(ctx.scale.scenario, uavs=n).survivors)
        seeds = ctx.scale.seeds_for(n)
        learned: dict[str, list[dict]] = {}
        curves: dict[str, list[list[dict]]] = {}
        # the ablation (the 3x3x3 parent) at the first size only; at the larger sizes only the 5x5x5 arm
        arms = ((PARENT, LOOKS), (CHILD, WIDE)) if size_i == 0 else ((CHILD, WIDE),)
        for arm, world in arms:
            runs = [ctx.train(ctx.config(n, seed, world=world, dqn=dqn)) for seed in range(seeds)]
            curves[arm] = [rows for _, rows in runs]
            learned[arm] = [e for folder, _ in runs for e in ctx.evaluate(n, "dqn", folder / "model.pt", world=world,
                                                                         traffic=True)]
            if arm == CHILD:
                for margin in MARGINS:
                    learned[f"{CHILD} + clearance {margin:g}"] = [
                        e for folder, _ in runs
                        for e in ctx.evaluate(n, "dqn", folder / "model.pt", world=world, traffic=True,
                                              clearance=margin)]
        policies = dict(learned)
        policies["greedy" + TRAFFIC] = ctx.evaluate(n, "greedy", world=LOOKS, traffic=True)
        policies["lawnmower" + TRAFFIC] = ctx.evaluate(n, "lawnmower", traffic=True)
        pairs = [(who, eps, name + TRAFFIC) for who, eps in learned.items() for name in ("greedy", "lawnmower")]
        evaluation_tables(report, n, f"held-out seeds (epsilon 0), global models, every policy with the traffic "
                          f"shield, {seeds} training seed(s); greedy reads the look map", policies, pairs)
        for who, eps in learned.items():
            report.claims.extend(ahead_claims(eps, policies, n, n_surv, f"the {who} global model", TRAFFIC))
        if PARENT in learned:
            report.claims.append(covers_and_finds_more(
                f"(ours) with {n} UAVs the 5x5x5 cube covers and finds more than the 3x3x3", learned[CHILD],
                learned[PARENT]))
        style = ("-", "--", ":")[size_i % 3]
        for arm in curves:
            j = (PARENT, CHILD).index(arm)
            for key, ax in zip(("survivors_found_pct", "collisions"), axes, strict=True):
                figures.seed_mean_line(ax, curves[arm], key, style, f"C{j}", f"{arm}, {n} UAVs")
    figures.training_axes(axes, ("survivors found per training episode (%)", "collisions per training episode"),
                          "training curves, mean of the seeds")
    report.figures.append(figures.save(fig, ctx.out / "clearance.png"))
    report.notes.append(
        f"Both trained arms are the looks report's child (the recipe trained and flown with the traffic shield, "
        f"look_window {LOOK_WINDOW}); the second has layers 2 (a 5x5x5 cube: 375 of the observation's floats "
        "instead of 81). The clearance rows fly the second arm's global model with the clearance shield at acting "
        "time (it learned without it). Learned rows pool the training seeds x the held-out episodes; a verdict "
        "compares the pooled samples (agrees only beyond the larger spread).")
    return report
