"""Sweeps over one setting at a time: RPR (Fig. 10), methods (Fig. 11), SRMB's phi and sigma
(Fig. 13) and the aggregators x K (Table II).

They run on one swarm size (``small`` by default: 10 UAVs, 200 episodes a run, so that a sweep fits
on the project's 2-core machine) with several seeds; every figure shows the spread over seeds and
every claim compares means over the same seeds. Collision experiments (RPR, sigma) train without
the shield, as the paper does: with it a learner never tries a move its observation shows blocked,
and the penalty has little left to teach.
"""

from __future__ import annotations

import math

import numpy as np

from services.experiments import figures
from services.experiments.base import Context
from services.experiments.measure import chain_verdict, column, combine, margin_verdict, smooth, spread, tail_mean
from services.experiments.report import Claim, Report, Table, fmt, pm
from services.experiments.runs import METHODS

NO_SHIELD = {"shield": False}
PHI_LAYERS = 4  # the phi sweep's cube depth L, the paper's (Fig. 13a)


def _runs(ctx: Context, **config) -> list[list[dict]]:
    """Every seed's episode rows of one configuration."""
    n = ctx.scale.uavs[0]
    return [ctx.train(ctx.config(n, seed, **config))[1] for seed in range(ctx.scale.seeds)]


def _tails(runs: list[list[dict]], key: str, tail: int) -> np.ndarray:
    """The last ``tail`` episodes' values of every seed, pooled (for box plots)."""
    return np.concatenate([column(rows, key)[-tail:] for rows in runs])


def _per_seed(runs: list[list[dict]], key: str, tail: int) -> list[float]:
    return [tail_mean(rows, key, tail) for rows in runs]


def rpr(ctx: Context) -> Report:
    values = ctx.scale.values
    runs = {v: _runs(ctx, world={"rpr": v}, dqn=NO_SHIELD) for v in values}
    t = ctx.scale.tail
    coll = {str(v): _tails(r, "collisions", t) for v, r in runs.items()}
    fail = {str(v): _tails(r, "detection_failures", t) for v, r in runs.items()}
    fig, (a, b) = figures.figure(2)
    figures.boxes(a, coll, "collisions per episode", "RPR")
    a.set_title(f"(a) collisions, last {t} episodes of each seed")
    figures.boxes(b, fail, "survivors in view but missed", "RPR")
    b.set_title("(b) detection failures")
    report = Report(
        "rpr",
        "Collisions and detection failures vs the reward-to-penalty ratio",
        "Fig. 10",
        ctx.scale.describe(),
        ctx.command,
        figures=[figures.save(fig, ctx.out / "rpr.png")],
    )
    med_c = {v: float(np.median(coll[str(v)])) for v in values}
    med_f = {v: float(np.median(fail[str(v)])) for v in values}
    report.tables.append(
        Table(
            "rpr",
            "Per RPR (collision penalty = r_s / RPR)",
            [
                "RPR",
                "penalty",
                "collisions median",
                "collisions IQR",
                "failures median",
                "failures IQR",
                "coverage % (mean of seeds)",
            ],
            [
                [
                    v,
                    10.0 / v,
                    med_c[v],
                    _iqr(coll[str(v)]),
                    med_f[v],
                    _iqr(fail[str(v)]),
                    pm(spread(_per_seed(runs[v], "coverage_pct", t))),
                ]
                for v in values
            ],
        )
    )
    lo, hi = values[0], values[-1]
    report.claims.append(
        Claim(
            "collisions rise with RPR (a smaller penalty)",
            f"median {fmt(med_c[lo], 0)} at RPR {lo}, {fmt(med_c[hi], 0)} at RPR {hi}",
            # per-seed means of the tail episodes: agrees only beyond the seed spread
            margin_verdict(_per_seed(runs[hi], "collisions", t), _per_seed(runs[lo], "collisions", t)),
        )
    )
    report.claims.append(
        Claim(
            "detection failures fall as RPR rises",
            f"median {fmt(med_f[lo], 0)} at RPR {lo}, {fmt(med_f[hi], 0)} at RPR {hi}",
            margin_verdict(_per_seed(runs[lo], "detection_failures", t), _per_seed(runs[hi], "detection_failures", t)),
        )
    )
    best = _balance(values, med_c, med_f)
    report.claims.append(
        Claim(
            "RPR 2 balances collisions and detection failures best",
            f"RPR {best} (smallest sum of both medians, each scaled to its range)",
            "agrees" if best == 2 else "differs",
        )
    )
    report.notes.append(
        "Trained without the shield (see the module docstring); the detection failure count is "
        "survivors inside a camera footprint that the detection draw missed."
    )
    return report


def _iqr(values: np.ndarray) -> str:
    q1, q3 = np.percentile(values, [25, 75])
    return f"{fmt(float(q1), 0)}-{fmt(float(q3), 0)}"


def _balance(values, a: dict, b: dict):
    def scaled(d: dict) -> dict:
        lo, hi = min(d.values()), max(d.values())
        return {k: (v - lo) / (hi - lo) if hi > lo else 0.0 for k, v in d.items()}

    sa, sb = scaled(a), scaled(b)
    return min(values, key=lambda v: sa[v] + sb[v])


def improved(ctx: Context) -> Report:
    n, t = ctx.scale.uavs[0], ctx.scale.tail
    trained = {m: [ctx.train(ctx.config(n, seed, method=m)) for seed in range(ctx.scale.seeds)] for m in METHODS}
    runs = {m: [rows for _, rows in r] for m, r in trained.items()}
    evals = {
        m: [e for folder, _ in r for e in ctx.evaluate(n, "dqn", folder / "resume.pt")] for m, r in trained.items()
    }
    fig, (a, b, c) = figures.figure(3, width=5.2)
    figures.curves(
        a,
        {METHODS[m].label: [column(r, "reward") for r in rs] for m, rs in runs.items()},
        max(1, t // 5),
        "total reward per episode",
    )
    a.set_title("(a) reward during training")
    dist = {
        METHODS[m].label: np.concatenate([e["detection_distances"] for e in es] or [np.zeros(0)])
        for m, es in evals.items()
    }
    top = max([float(d.max()) for d in dist.values() if d.size] or [1.0])
    figures.histograms(b, dist, "detection distance (cells)", np.linspace(0, np.ceil(top) + 1, 16))
    b.set_title("(b) detection distances (epsilon 0)")
    figures.kdes(
        c,
        {METHODS[m].label: np.concatenate([e["unique_cells_per_uav"] for e in es]) for m, es in evals.items()},
        "unique cells per UAV in an episode",
    )
    c.set_title("(c) unique cell visits (Fig. 12b)")
    report = Report(
        "improved",
        "DRL vs federated DRL vs SRMB-FDRL",
        "Fig. 11 (and Fig. 12b)",
        ctx.scale.describe(),
        ctx.command,
        figures=[figures.save(fig, ctx.out / "improved.png")],
    )
    reward = {m: _per_seed(r, "reward", t) for m, r in runs.items()}
    cover = {m: _per_seed(r, "coverage_pct", t) for m, r in runs.items()}
    window = max(1, t // 5)
    level = _common_level([column(r, "reward") for rs in runs.values() for r in rs], window)
    conv = {m: [_episodes_to(column(r, "reward"), window, level) for r in rs] for m, rs in runs.items()}
    rows = [
        [
            METHODS[m].label,
            pm(spread(reward[m]), 0),
            pm(spread(cover[m])),
            pm(spread(_per_seed(runs[m], "survivors_found_pct", t))),
            pm(spread(conv[m]), 0),
            pm(spread([e["detection_distance_mean"] for e in evals[m]]), 2),
            pm(spread([e["coverage_pct"] for e in evals[m]])),
        ]
        for m in METHODS
    ]
    report.tables.append(
        Table(
            "methods",
            f"Last {t} training episodes per seed, then epsilon-0 evaluation (convergence: episodes until the "
            f"{window}-episode mean reward first reaches {level:,.0f}, 95 % of the lowest run's peak)",
            [
                "method",
                "reward",
                "coverage %",
                "survivors found %",
                "episodes to converge",
                "detection distance (eval)",
                "coverage % (eval)",
            ],
            rows,
        )
    )
    report.tables.append(
        Table(
            "per_seed",
            "Per seed (mean of the last episodes)",
            ["seed", *(f"{m} {k}" for m in METHODS for k in ("reward", "coverage %"))],
            [[s, *(v for m in METHODS for v in (reward[m][s], cover[m][s]))] for s in range(ctx.scale.seeds)],
        )
    )
    mean = {m: float(np.mean(reward[m])) for m in METHODS}
    order = sorted(METHODS, key=lambda m: -mean[m])
    report.claims.append(
        Claim(
            "SRMB-FDRL > FDRL > DRL in reward",
            " > ".join(f"{METHODS[m].label} {pm(spread(reward[m]), 0)}" for m in order),
            chain_verdict([reward["srmb-fdrl"], reward["fdrl"], reward["drl"]]),
        )
    )
    wins_r = sum(a > b for a, b in zip(reward["srmb-fdrl"], reward["drl"], strict=True))
    wins_c = sum(a > b for a, b in zip(cover["srmb-fdrl"], cover["drl"], strict=True))
    s = ctx.scale.seeds
    both = (margin_verdict(reward["srmb-fdrl"], reward["drl"]), margin_verdict(cover["srmb-fdrl"], cover["drl"]))
    report.claims.append(
        Claim(
            "(ours, a faithful comparator) SRMB-FDRL beats plain independent DQN in reward and coverage on the "
            "same seeds",
            f"reward higher on {wins_r}/{s} seeds, coverage higher on {wins_c}/{s} seeds "
            f"(by more than the seed spread: reward {both[0]}, coverage {both[1]})",
            "agrees" if both == ("agrees", "agrees") else "differs" if both == ("differs", "differs") else "partly",
        )
    )
    dist = {m: [e["detection_distance_mean"] for e in evals[m]] for m in METHODS}
    others = [m for m in METHODS if m != "srmb-fdrl"]
    report.claims.append(
        Claim(
            "SRMB-FDRL detects from the farthest (safer) distances",
            ", ".join(f"{METHODS[m].label} {pm(spread(dist[m]), 2)}" for m in METHODS) + " (evaluation episodes)",
            combine([margin_verdict(dist["srmb-fdrl"], dist[m]) for m in others]),
        )
    )
    report.claims.append(
        Claim(
            "SRMB-FDRL converges fastest",
            ", ".join(f"{METHODS[m].label} {pm(spread(conv[m]), 0)} episodes" for m in METHODS),
            combine([margin_verdict(conv[m], conv["srmb-fdrl"]) for m in others]),
        )
    )
    return report


def _common_level(rewards: list[np.ndarray], window: int) -> float:
    """A reward level every run reaches: 95 % of the lowest peak of the runs' smoothed curves."""
    return 0.95 * min(float(np.nanmax(smooth(r, window))) for r in rewards)


def _episodes_to(reward: np.ndarray, window: int, level: float) -> float:
    """Episodes until the smoothed reward first reaches ``level`` (convergence speed on a common bar)."""
    hit = np.flatnonzero(smooth(reward, window) >= level)
    return float(hit[0] + 1) if hit.size else float(len(reward))


def srmb(ctx: Context) -> Report:
    phis, sigmas = ctx.scale.values
    t = ctx.scale.tail
    layers = PHI_LAYERS if not ctx.quick else 1
    by_phi = {p: _runs(ctx, world={"layers": layers}, dqn={"phi": p, "sigma": 0.7}) for p in phis}
    by_sigma = {s: _runs(ctx, world={"rpr": 1.0}, dqn={"phi": 1.0, "sigma": s, **NO_SHIELD}) for s in sigmas}
    fig, (a, b) = figures.figure(2)
    figures.curves(
        a,
        {f"phi {p}": [column(r, "coverage_pct") for r in rs] for p, rs in by_phi.items()},
        max(1, t // 5),
        "area covered (%)",
    )
    a.set_title("(a) coverage for phi (sigma 0.7)")
    figures.curves(
        b,
        {f"sigma {s}": [column(r, "collisions") for r in rs] for s, rs in by_sigma.items()},
        max(1, t // 5),
        "collisions per episode",
    )
    b.set_title("(b) collisions for sigma (phi 1, RPR 1, no shield)")
    report = Report(
        "srmb",
        "SRMB's sorting parameter phi and batch share sigma",
        "Fig. 13",
        ctx.scale.describe(),
        ctx.command,
        figures=[figures.save(fig, ctx.out / "srmb.png")],
    )
    cov = {p: spread(_per_seed(r, "coverage_pct", t)) for p, r in by_phi.items()}
    coll = {s: spread(_per_seed(r, "collisions", t)) for s, r in by_sigma.items()}
    report.tables.append(
        Table(
            "phi",
            f"phi (sigma 0.7): mean of the last {t} episodes",
            ["phi", "coverage %", "survivors found %"],
            [[str(p), pm(cov[p]), pm(spread(_per_seed(by_phi[p], "survivors_found_pct", t)))] for p in phis],
        )
    )
    report.tables.append(
        Table(
            "sigma",
            f"sigma (phi 1, RPR 1, no shield): mean of the last {t} episodes",
            ["sigma", "collisions", "coverage %"],
            [[str(s), pm(coll[s], 0), pm(spread(_per_seed(by_sigma[s], "coverage_pct", t)))] for s in sigmas],
        )
    )
    best_phi = max(phis, key=lambda p: cov[p]["mean"])
    report.claims.append(
        Claim(
            "phi between 0.5 and 0.75 gives the best coverage",
            f"best phi {best_phi} (" + ", ".join(f"{p}: {cov[p]['mean']:.1f} %" for p in phis) + ")",
            "differs" if not 0.5 <= best_phi <= 0.75 else
            "agrees" if all(margin_verdict(_per_seed(by_phi[best_phi], "coverage_pct", t),
                                           _per_seed(by_phi[p], "coverage_pct", t)) == "agrees"
                            for p in phis if not 0.5 <= p <= 0.75) else "partly",
        )
    )
    lo, hi = sigmas[0], sigmas[-1]
    # the claim has three parts: the ends apart by more than the spread, and each end the extreme
    ends = margin_verdict(_per_seed(by_sigma[lo], "collisions", t), _per_seed(by_sigma[hi], "collisions", t))
    fewest, most = (f(sigmas, key=lambda s: coll[s]["mean"]) for f in (min, max))
    order = "" if (fewest, most) == (hi, lo) else f"; the fewest at sigma {fewest}, the most at sigma {most}"
    report.claims.append(
        Claim(
            "a higher sigma gives fewer collisions (sigma 1 the fewest, sigma 0 the most)",
            ", ".join(f"sigma {s}: {coll[s]['mean']:.0f}" for s in sigmas) + order,
            "partly" if ends == "agrees" and order else ends,
        )
    )
    report.notes.append(
        f"The paper's Fig. 13(a) uses L = 4; the phi runs here use L = {layers}. An experience is significant "
        "when an obstacle or survivor lies within ceil(phi L) layers, "
        f"so with L = {layers} the phi values mean "
        + ", ".join(f"{p}: {math.ceil(p * layers) if p else 'encounters only'}" for p in phis)
        + " (equal values train identical runs). The sigma runs keep the scenario's L (1)."
    )
    return report


ALGORITHMS = ("fedsgd", "fedavg", "fedma")
PAPER_TABLE_II = {
    "fedsgd": (832, 1578, 1892, 1209, 782),
    "fedavg": (1578, 1892, 2378, 2128, 2067),
    "fedma": (1123, 1592, 1928, 1683, 1389),
}
PAPER_K = (1, 3, 6, 9, 12)


def aggregators(ctx: Context) -> Report:
    ks, t = ctx.scale.values, ctx.scale.tail
    reward = {(alg, k): _per_seed(_runs(ctx, aggregator=alg, k=k), "reward", t) for alg in ALGORITHMS for k in ks}
    fig, (a,) = figures.figure(1, width=7.0)
    for j, alg in enumerate(ALGORITHMS):
        means = [float(np.mean(reward[alg, k])) for k in ks]
        stds = [float(np.std(reward[alg, k])) for k in ks]
        a.errorbar(ks, means, yerr=stds, color=f"C{j}", marker="o", capsize=3, label=alg)
    a.set_xlabel("K (episodes between aggregations)")
    a.set_ylabel(f"total reward per episode (last {t} episodes)")
    a.set_xticks(list(ks))
    a.grid(alpha=0.3)
    a.legend()
    report = Report(
        "aggregators",
        "Aggregation algorithms x K",
        "Table II",
        ctx.scale.describe(),
        ctx.command,
        figures=[figures.save(fig, ctx.out / "aggregators.png")],
    )
    report.tables.append(
        Table(
            "aggregators",
            f"Total reward per episode, mean of the last {t} episodes (± over seeds)",
            ["algorithm", *(f"K={k}" for k in ks)],
            [[alg, *(pm(spread(reward[alg, k]), 0) for k in ks)] for alg in ALGORITHMS],
        )
    )
    report.tables.append(
        Table(
            "paper_table_ii",
            "The paper's Table II (total reward after 1000 episodes)",
            ["algorithm", *(f"K={k}" for k in PAPER_K)],
            [[alg, *PAPER_TABLE_II[alg]] for alg in ALGORITHMS],
        )
    )
    mean = {key: float(np.mean(v)) for key, v in reward.items()}
    best_alg = max(ALGORITHMS, key=lambda alg: max(mean[alg, k] for k in ks))
    best_cell = {alg: max(ks, key=lambda k, alg=alg: mean[alg, k]) for alg in ALGORITHMS}
    rivals = [margin_verdict(reward["fedavg", best_cell["fedavg"]], reward[alg, best_cell[alg]])
              for alg in ALGORITHMS if alg != "fedavg"]
    report.claims.append(
        Claim(
            "FedAvg gives the highest total reward",
            f"best: {best_alg} ("
            + ", ".join(f"{alg} {pm(spread(reward[alg, best_cell[alg]]), 0)} at K {best_cell[alg]}"
                        for alg in ALGORITHMS)
            + "; each at its best K, ± over seeds)",
            "agrees" if all(v == "agrees" for v in rivals)
            # another rule ahead of FedAvg by more than the spread: differs; ahead within it: a tie, partly
            else "differs" if best_alg != "fedavg" and margin_verdict(
                reward[best_alg, best_cell[best_alg]], reward["fedavg", best_cell["fedavg"]]) == "agrees"
            else "partly",
        )
    )
    best_k = max(ks, key=lambda k: mean["fedavg", k])
    report.claims.append(
        Claim(
            "FedAvg's best K is 6",
            f"best K {best_k}",
            "not comparable" if 6 not in ks else "differs" if best_k != 6 else
            "agrees" if all(margin_verdict(reward["fedavg", 6], reward["fedavg", k]) == "agrees" for k in ks if k != 6)
            else "partly",
        )
    )
    weakest = [margin_verdict(reward[alg, k], reward["fedsgd", k]) for k in ks for alg in ("fedavg", "fedma")]
    report.claims.append(
        Claim(
            "FedSGD gives the lowest total reward at every K",
            ", ".join(f"K {k}: fedsgd {mean['fedsgd', k]:,.0f} vs fedavg {mean['fedavg', k]:,.0f}, "
                      f"fedma {mean['fedma', k]:,.0f}" for k in ks),
            combine(weakest),
        )
    )
    report.notes.append(
        "FedSGD is McMahan et al.'s: the UAVs train nothing locally, fly the global model, and every round a "
        "fraction (0.5) of them sends the gradient of its DQN loss at it (16 minibatches of its own replay); the "
        "server takes one SGD step (0.05) on their mean. With one step per round it moves the model far less "
        "than FedAvg, whose UAVs take hundreds of local steps between rounds. FedMA is Wang et al.'s: layer by "
        "layer matching with 20 local retraining steps above each frozen matched layer."
    )
    spread_k = max(mean["fedavg", k] for k in ks) - min(mean["fedavg", k] for k in ks)
    noise = float(np.mean([np.std(reward["fedavg", k]) for k in ks]))
    report.notes.append(
        f"FedAvg's range over K is {spread_k:,.0f} against a seed spread of {noise:,.0f} (mean std): "
        "differences smaller than the seed spread are not resolved at this scale."
    )
    report.notes.append(
        "The paper's absolute rewards are on its own reward scale; compare the orderings, not the values."
    )
    return report
