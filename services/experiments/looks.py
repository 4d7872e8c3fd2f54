"""``dreus experiment looks``: the look map added to the best recipe so far (ours, beyond the paper).

Why: with the traffic shield, 50 learned UAVs cover more than greedy but find no more survivors.
A count of camera looks showed why: both policies look at 97 % of the survivors at least once an
episode; what is not found was looked at and missed (a look at the survey altitude detects with
p = 0.28). The coverage window says where a UAV has been, not how well it saw. The look map
(``WorldConfig.look_window``) adds, around each UAV, the chance that a survivor in each cell would
still be missed by every look so far, so a UAV can learn to look again where looks were few or far.

The parent is the ``traffic`` report's best arm (the recipe, trained and flown with the traffic
shield); the child is the same with the look map. The parent is trained at the first swarm size
only (the ablation); at the larger sizes only the child is, against the heuristics. Greedy is
given the map too, as it reads the same shared map a learner observes (``policies.LOOK_WEIGHT``),
so the bar is the stronger greedy; greedy without the map is reported beside it.
"""

from __future__ import annotations

from services.env.config import load_scenario
from services.experiments import figures
from services.experiments.archive import has_swarm
from services.experiments.base import Context
from services.experiments.levers import LOOK_WINDOW, kept
from services.experiments.recipe import TRAFFIC, evaluation_tables
from services.experiments.report import Report
from services.experiments.swarm import ahead_claims
from services.experiments.traffic import covers_and_finds_more

LOOKS = {"look_window": LOOK_WINDOW}
ARMS = {"recipe + traffic shield": {}, "recipe + traffic shield + look map": LOOKS}  # arm -> world overrides
FILES = (("swarm", "resume.pt"), ("global model", "model.pt"))


def looks(ctx: Context) -> Report:
    dqn = {**kept(ctx.scale.scenario).dqn, "traffic": True}
    report = Report("looks", "The look map: how well the cameras saw, beside where the UAVs have been",
                    "(none: ours, beyond the paper)", ctx.scale.describe(), ctx.command)
    fig, axes = figures.figure(2)
    left_out: set[str] = set()  # arms whose runs came from the archive, without the swarm's own networks
    for size_i, n in enumerate(ctx.scale.uavs):
        n_surv = max(1, load_scenario(ctx.scale.scenario, uavs=n).survivors)
        learned: dict[str, list[dict]] = {}
        arms = ARMS if size_i == 0 else dict(list(ARMS.items())[1:])
        curves: dict[str, list[list[dict]]] = {arm: [] for arm in arms}
        seeds = ctx.scale.seeds_for(n)
        for arm, world in arms.items():
            runs = [ctx.train(ctx.config(n, seed, world=world, dqn=dqn)) for seed in range(seeds)]
            curves[arm] = [rows for _, rows in runs]
            swarm = all(has_swarm(folder) for folder, _ in runs)
            if not swarm:
                left_out.add(f"{arm} at {n} UAVs")
            for which, file in FILES if swarm else FILES[1:]:
                for folder, _ in runs:
                    learned.setdefault(f"{arm}, {which}", []).extend(
                        ctx.evaluate(n, "dqn", folder / file, world=world, traffic=True))
        policies = dict(learned)
        policies["greedy" + TRAFFIC] = ctx.evaluate(n, "greedy", world=LOOKS, traffic=True)
        policies["greedy" + TRAFFIC + ", without the look map"] = ctx.evaluate(n, "greedy", traffic=True)
        policies["lawnmower" + TRAFFIC] = ctx.evaluate(n, "lawnmower", traffic=True)
        pairs = [(who, eps, name + TRAFFIC) for who, eps in learned.items() for name in ("greedy", "lawnmower")]
        evaluation_tables(report, n, f"held-out seeds (epsilon 0), every policy with the traffic shield, "
                          f"{seeds} training seeds; greedy reads the look map where the row does not "
                          "say otherwise", policies, pairs)
        child = list(ARMS)[1]
        for which, _ in FILES:
            if f"{child}, {which}" not in learned:
                continue
            report.claims.extend(ahead_claims(learned[f"{child}, {which}"], policies, n, n_surv,
                                              f"the {which} with the look map", TRAFFIC))
            if len(arms) < len(ARMS) or f"{list(ARMS)[0]}, {which}" not in learned:
                continue
            mine, parent = learned[f"{child}, {which}"], learned[f"{list(ARMS)[0]}, {which}"]
            report.claims.append(covers_and_finds_more(
                f"(ours) with {n} UAVs the {which} with the look map covers and finds more than without it",
                mine, parent))
        style = ("-", "--", ":")[size_i % 3]
        for j, arm in enumerate(ARMS):
            if arm not in arms:
                continue
            for key, ax in zip(("survivors_found_pct", "coverage_pct"), axes, strict=True):
                figures.seed_mean_line(ax, curves[arm], key, style, f"C{j}", f"{arm}, {n} UAVs")
    figures.training_axes(axes, ("survivors found per training episode (%)", "coverage per training episode (%)"),
                          "training curves, mean of the seeds")
    report.figures.append(figures.save(fig, ctx.out / "looks.png"))
    if left_out:
        report.notes.append("No swarm rows (each UAV its own network) for " + ", ".join(sorted(left_out)) + ": those "
                            "runs were restored from the run archive (`docs/results/runs`), which keeps the global "
                            "model and the episode rows but not the swarm's networks (`resume.pt`).")
    report.notes.append(f"Both arms are the recipe (SRMB-FDRL, FedAvg every 6 episodes, the shield, the survey "
                        f"altitude only) trained and flown with the traffic shield; the child adds look_window "
                        f"{LOOK_WINDOW} (a {2 * LOOK_WINDOW + 1} x {2 * LOOK_WINDOW + 1} window of the look map). "
                        "Learned rows pool the training seeds x the held-out episodes; a verdict compares the "
                        "pooled samples (agrees only beyond the larger spread).")
    report.notes.append("Greedy's weight on the look map (LOOK_WEIGHT = 1, against 1 for the reward map) was chosen "
                        "on training seeds 0-2 at 50 UAVs, not on the held-out seeds: coverage / found with the "
                        "traffic shield 73.0 / 87.1 % at weight 0, 73.9 / 88.5 at 0.5, 74.2 / 89.7 at 1, 73.8 / 90.6 "
                        "at 2, 73.1 / 91.2 at 4, 72.1 / 89.3 at 8; without the shield 71.3 / 86.1 at 0, 73.1 / 89.2 "
                        "at 1, 72.5 / 89.3 at 2, 70.8 / 89.8 at 4. Weight 1 has the best coverage in both and the "
                        "best sum of the two without the shield (tied with 2 over both).")
    report.notes.append("A lever measured with the look map and not kept: the survivor reward r_s x 4 (40, with RPR 8 "
                        "so that a collision still costs 5), seed 0, trained 241 of 500 episodes beside the child's "
                        "seed 0 on the same training worlds: the training curves stay within half a point of each "
                        "other on coverage and survivors found in every 25-episode window (episodes 226-241: 73.2 vs "
                        "72.9 % covered, 86.4 vs 86.4 % found), so it was stopped there. The ground reward map is most "
                        "of the return (a Q value of about 330 in both), and a larger detection reward does not move "
                        "where the swarm looks.")
    report.notes.append("Levers measured on the child and not kept (50 UAVs, seed 0, the same training worlds; "
                        "held-out figures are the global model's over the 5 held-out episodes, against the child's "
                        "seed 0 at 78.9 ± 1.4 % covered, 89.1 ± 0.8 % found, 20 collisions): "
                        "(1) a look reward (`look_reward`, a reward per unit of the look map a camera removes, so "
                        "that a look pays what it is expected to detect before it detects): at 5, 77.4 ± 1.4 % "
                        "covered, 88.2 ± 1.7 % found, 28 collisions; at 15, stopped at episode 213 with its training "
                        "curve 4.7 points behind on coverage and 0.3 ahead on survivors found (episodes 201-213); "
                        "(2) double DQN: 79.6 ± 0.7 % covered, 88.8 ± 0.8 % found, 18 collisions, a tie; "
                        "(3) gamma 0.99 (0.95 in the recipe): stopped at episode 94, its training curve 6.6 points "
                        "behind on coverage and 4.9 on survivors found (episodes 76-94); "
                        "(4) n-step returns, n = 3 (`--n-step 3`, `services/uav/nstep.py`): stopped at episode 147, "
                        "its training curve 7.3 points behind on coverage and 3.8 on survivors found (episodes "
                        "125-146) and falling further behind in every 25-episode window after the first; "
                        "(5) gamma 0.9: trained to 500 episodes (archived: `docs/results/runs/"
                        "paper-u50-fedavg-k6-s0-e500-526a78a6`), ahead on coverage early in training (4.6 points at "
                        "episodes 125-149) and 0.6 ahead, 1.9 behind on survivors found at episodes 450-499; held "
                        "out 79.8 ± 1.7 % covered, 88.2 ± 1.5 % found, 16 collisions, finding faster in mid-episode "
                        "(255 survivors by step 100 against the child's 243 and greedy's 259) and fewer by the end "
                        "(441 against 446): a tie within the spread on every measure.")
    report.notes.append("A lever measured at acting time only, not kept: a heuristic prior, the swarm acting on Q + "
                        "lambda x greedy's move scores (normalised to [0, 1] over the allowed moves), with the "
                        "gamma 0.9 run's global model, 50 UAVs, traffic shield, on seeds 0-4 (not the held-out "
                        "ones): greedy 74.6 % covered / 90.3 % found; lambda 0 79.0 / 86.4, 1 78.2 / 87.2, 4 "
                        "79.4 / 87.4, 20 80.1 / 88.1, 50 79.4 / 89.1, 200 77.5 / 89.2. Even where greedy's "
                        "scores decide every horizontal move the swarm finds no more than greedy, so the prior "
                        "buys coverage, not survivors, and the policy it gives is no longer the learned one.")
    report.notes.append("Where the learned swarm is behind (50 UAVs, the child's seed 0 against greedy with the map, "
                        "held-out episodes 0-2): it finds more slowly in mid-episode and catches up at the end, "
                        "survivors found 48.0 against 52.4 % at step 100, 63.4 against 68.1 % at step 150, 82.8 "
                        "against 83.6 % at step 250 and 88.5 against 88.0 % at step 300; it covers less until step "
                        "about 150 and more after. Every collision of the shielded policies there is a debris strike "
                        "(a debris cube moving into a UAV's), at the same exposure: 0.27 debris cubes next to a UAV "
                        "per UAV-step for both the learned swarm and lawnmower (0.28 for greedy); over 2 episodes, "
                        "23 strikes an episode for the learned swarm against 15.5 for lawnmower.")
    return report
