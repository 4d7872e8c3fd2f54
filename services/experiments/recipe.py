"""``dreus experiment recipe``: the paper's method with the levers that stay, on several training seeds,
against greedy and lawnmower on the same held-out seeds (the issue's bar for a learned swarm).

The recipe is SRMB-FDRL (a DQN per UAV with the SRMB, FedAvg every 6 episodes, the shield) plus the
levers that ``dreus experiment levers`` kept (:func:`~services.experiments.levers.kept`). Each training
seed's swarm (every UAV's own network, ``resume.pt``) and global model (``model.pt``) fly the same
held-out episodes as the baselines; the learned rows pool every seed's episodes, so their spread holds
the seed-to-seed spread as well as the episode-to-episode one. Beside the verdicts (which compare
the pooled samples, see ``margin_verdict``) the report gives the paired difference: learned minus
baseline on the same world, episode by episode, which removes how hard each world is.
"""

from __future__ import annotations

import numpy as np

from services.env.config import load_scenario
from services.experiments import figures
from services.experiments.base import Context
from services.experiments.levers import kept
from services.experiments.measure import spread
from services.experiments.report import Report, Table, pm
from services.experiments.swarm import EVAL_HEADER, _eval_rows, _steps_text, _steps_to, ahead_claims

BASELINES = ("greedy", "lawnmower", "random")
TRAFFIC = " + traffic shield"  # services.uav.traffic: an acting-time filter, given to the heuristics as well


def _paired(ours: list[dict], theirs: list[dict], key: str) -> dict[str, float]:
    """Learned minus baseline on the same held-out seed, over every training seed's episodes."""
    by_seed = {e["seed"]: e[key] for e in theirs}
    return spread([e[key] - by_seed[e["seed"]] for e in ours if e["seed"] in by_seed])


def evaluation_tables(report: Report, n: int, caption: str, policies: dict[str, list[dict]],
                      pairs: list[tuple[str, list[dict], str]], extra_rows: list[list] = ()) -> None:
    """Add ``n`` UAVs' held-out table, its paired-difference table (``pairs``: learned label, its
    episodes, the baseline's name) and the per-episode data to ``report``."""
    rows = [[*_eval_rows(name, eps), _steps_text(_steps_to(eps, "coverage_per_step", 90))]
            for name, eps in policies.items()]
    report.tables.append(Table(f"evaluation_u{n}", f"{n} UAVs: {caption}", [*EVAL_HEADER, "mean steps to 90 % covered"],
                               rows + list(extra_rows)))
    paired = [[who, name, *(pm(_paired(eps, policies[name], key)) for key in
                            ("coverage_pct", "survivors_found_pct", "collisions"))] for who, eps, name in pairs]
    report.tables.append(Table(f"paired_u{n}", f"{n} UAVs: learned minus baseline, same world, episode by episode",
                               ["learned", "baseline", "coverage points", "found points", "collisions"], paired))
    report.data[f"evaluations_u{n}"] = {
        name: [{k: e[k] for k in ("seed", "coverage_pct", "survivors_found_pct", "collisions", "steps_to_90")}
               for e in eps] for name, eps in policies.items()}


def recipe(ctx: Context) -> Report:
    lever = kept(ctx.scale.scenario)
    report = Report("recipe", "The learned swarm (the paper's method + the levers kept) against the heuristics",
                    "(none: ours, beyond the paper)", ctx.scale.describe(), ctx.command)
    fig, axes = figures.figure(2)
    for size_i, n in enumerate(ctx.scale.uavs):
        n_surv = max(1, load_scenario(ctx.scale.scenario, uavs=n).survivors)
        swarm, global_model, shielded, shielded_global, per_seed = [], [], [], [], []
        for seed in range(ctx.scale.seeds):
            folder, _ = ctx.train(ctx.config(n, seed, dqn=lever.dqn))
            eps = ctx.evaluate(n, "dqn", folder / "resume.pt")
            swarm += eps
            global_model += ctx.evaluate(n, "dqn", folder / "model.pt")
            shielded += ctx.evaluate(n, "dqn", folder / "resume.pt", traffic=True)
            shielded_global += ctx.evaluate(n, "dqn", folder / "model.pt", traffic=True)
            per_seed.append(_eval_rows(f"swarm, training seed {seed}", eps))
        policies = {"recipe swarm (all seeds)": swarm, "recipe global model (all seeds)": global_model,
                    f"recipe swarm{TRAFFIC} (all seeds)": shielded,
                    f"recipe global model{TRAFFIC} (all seeds)": shielded_global}
        policies.update({name: ctx.evaluate(n, name) for name in BASELINES})
        policies.update({name + TRAFFIC: ctx.evaluate(n, name, traffic=True) for name in BASELINES[:2]})
        pairs = [("recipe swarm", swarm, name) for name in BASELINES[:2]]
        pairs += [(f"recipe swarm{TRAFFIC}", shielded, name + TRAFFIC) for name in BASELINES[:2]]
        pairs += [(f"recipe global model{TRAFFIC}", shielded_global, name + TRAFFIC) for name in BASELINES[:2]]
        evaluation_tables(report, n, f"held-out seeds (epsilon 0), {ctx.scale.seeds} training seeds, "
                          f"{lever.label[2:]}", policies, pairs, [[*r, ""] for r in per_seed])
        report.claims.extend(ahead_claims(swarm, policies, n, n_surv, "the recipe's swarm"))
        report.claims.extend(ahead_claims(global_model, policies, n, n_surv, "the recipe's global model"))
        report.claims.extend(ahead_claims(shielded, policies, n, n_surv, f"the recipe's swarm{TRAFFIC}"))
        report.claims.extend(ahead_claims(shielded, policies, n, n_surv, f"the recipe's swarm{TRAFFIC}", TRAFFIC))
        report.claims.extend(ahead_claims(shielded_global, policies, n, n_surv, f"the recipe's global model{TRAFFIC}",
                                          TRAFFIC))
        for j, (name, eps) in enumerate(policies.items()):
            found = np.mean([np.asarray(e["found_per_step"]) / n_surv * 100 for e in eps], axis=0)
            cov = np.mean([e["coverage_per_step"] for e in eps], axis=0)
            style = ("-", "--", ":")[size_i % 3]
            axes[0].plot(np.arange(1, len(found) + 1), found, style, color=f"C{j}", label=f"{name}, {n} UAVs")
            axes[1].plot(np.arange(1, len(cov) + 1), cov, style, color=f"C{j}", label=f"{name}, {n} UAVs")
    for ax, label in zip(axes, ("survivors found (%)", "area covered (%)"), strict=True):
        ax.set(xlabel="step", ylabel=label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    axes[0].set_title(f"mean of the held-out episodes ({ctx.scale.seeds} training seeds pooled)")
    report.figures.append(figures.save(fig, ctx.out / "recipe.png"))
    report.notes.append(f"The recipe: the paper's method (SRMB-FDRL: phi 0.75, sigma 0.66, FedAvg every 6 "
                        f"episodes, the shield) {lever.label}. Learned rows pool {ctx.scale.seeds} training seeds x "
                        f"{ctx.scale.eval_episodes} held-out episodes; a verdict compares those pooled samples with "
                        "the baseline's episodes (agrees only beyond the larger spread).")
    report.notes.append("The traffic shield (services/uav/traffic.py) is an acting-time filter, not part of the "
                        "training: of the UAVs within one cell of a cube (the only ones that can enter it), one "
                        "has the right of way (the first by a fixed hash of its cell) and the others do not move "
                        "into it, read from the UAVs' positions (what Remote ID broadcasts), so no two moves clash; "
                        "the networks learned without it. Greedy and lawnmower are given the same shield in "
                        f"the rows '...{TRAFFIC}', so that a claim against them is like for like; the rows without "
                        "it are the baselines as before.")
    return report
