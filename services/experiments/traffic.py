"""``dreus experiment traffic``: the traffic shield added at acting time or learned with, against the
heuristics given the same shield (ours, beyond the paper).

The recipe report shows the shield as an acting-time filter on networks that learned without it,
and that the heuristics gain from it as much (greedy most). Here the recipe is also trained with
the shield on (``DQNConfig.traffic``: it acts and explores with it, the targets stay without it),
so that a learner that never wastes a step on a clash during training can learn around the
others' right of way. Both learned arms fly the held-out episodes with the shield; the heuristics
fly with it too, so every comparison is like for like. The training curves show what the shield
does during training (collisions per episode, coverage).
"""

from __future__ import annotations

from services.env.config import load_scenario
from services.experiments import figures
from services.experiments.base import Context
from services.experiments.levers import kept
from services.experiments.measure import margin_verdict, spread
from services.experiments.recipe import TRAFFIC, evaluation_tables
from services.experiments.report import Claim, Report, pm
from services.experiments.swarm import ahead_claims

ARMS = ("added at acting time", "learned with")
FILES = (("swarm", "resume.pt"), ("global model", "model.pt"))  # every UAV's own network; the global one


def covers_and_finds_more(claim: str, mine: list[dict], parent: list[dict]) -> Claim:
    """A variant against the run it changes, on coverage and survivors found (pooled held-out episodes):
    agrees where both are ahead beyond the spread, differs where neither is."""
    keys = ("coverage_pct", "survivors_found_pct")
    verdicts = [margin_verdict([e[k] for e in mine], [e[k] for e in parent]) for k in keys]
    text = ", ".join(f"{k.removesuffix('_pct').replace('_', ' ')}: {pm(spread([e[k] for e in mine]))} vs "
                     f"{pm(spread([e[k] for e in parent]))}" for k in keys)
    verdict = "agrees" if all(v == "agrees" for v in verdicts) else (
        "differs" if all(v == "differs" for v in verdicts) else "partly")
    return Claim(claim, text, verdict)


def traffic(ctx: Context) -> Report:
    lever = kept(ctx.scale.scenario)
    report = Report("traffic", "The traffic shield: added at acting time or learned with",
                    "(none: ours, beyond the paper)", ctx.scale.describe(), ctx.command)
    fig, axes = figures.figure(2)
    for size_i, n in enumerate(ctx.scale.uavs):
        n_surv = max(1, load_scenario(ctx.scale.scenario, uavs=n).survivors)
        learned: dict[str, list[dict]] = {}
        curves: dict[str, list[list[dict]]] = {}
        for arm, dqn in zip(ARMS, (lever.dqn, {**lever.dqn, "traffic": True}), strict=True):
            learned.update({f"{which}, shield {arm}": [] for which, _ in FILES})
            curves[arm] = []
            for seed in range(ctx.scale.seeds):
                folder, rows = ctx.train(ctx.config(n, seed, dqn=dqn))
                curves[arm].append(rows)
                for which, file in FILES:
                    learned[f"{which}, shield {arm}"] += ctx.evaluate(n, "dqn", folder / file, traffic=True)
        policies = dict(learned)
        policies.update({name + TRAFFIC: ctx.evaluate(n, name, traffic=True) for name in ("greedy", "lawnmower")})
        pairs = [(who, eps, name + TRAFFIC) for who, eps in learned.items() for name in ("greedy", "lawnmower")]
        evaluation_tables(report, n, f"held-out seeds (epsilon 0), every policy with the traffic shield, "
                          f"{ctx.scale.seeds} training seeds, {lever.label[2:]}", policies, pairs)
        for who, eps in learned.items():
            report.claims.extend(ahead_claims(eps, policies, n, n_surv, f"the recipe's {who}", TRAFFIC))
        for which in ("swarm", "global model"):
            after, during = learned[f"{which}, shield {ARMS[0]}"], learned[f"{which}, shield {ARMS[1]}"]
            report.claims.append(covers_and_finds_more(
                f"(ours) with {n} UAVs the {which} that learned with the shield covers more and finds more than the "
                "one given it at acting time only", during, after))
        style = ("-", "--", ":")[size_i % 3]
        for j, arm in enumerate(ARMS):
            for key, ax in zip(("collisions", "coverage_pct"), axes, strict=True):
                figures.seed_mean_line(ax, curves[arm], key, style, f"C{j}", f"trained, shield {arm}, {n} UAVs")
    figures.training_axes(axes, ("collisions per training episode", "coverage per training episode (%)"),
                          f"training curves, mean of {ctx.scale.seeds} seeds")
    report.figures.append(figures.save(fig, ctx.out / "traffic.png"))
    report.notes.append(f"Both arms are the recipe (SRMB-FDRL, FedAvg every 6 episodes, the shield) {lever.label}; "
                        "'learned with' also has DQNConfig.traffic on in training (acting and exploring; the "
                        "targets' max stays over the observation shield's moves). Every row flies the held-out "
                        "episodes with the traffic shield (services/uav/traffic.py). Learned rows pool "
                        f"{ctx.scale.seeds} training seeds x {ctx.scale.eval_episodes} held-out episodes; a verdict "
                        "compares the pooled samples (agrees only beyond the larger spread).")
    return report
