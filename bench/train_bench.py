"""Training benchmark: agent-steps/s with learning, GFLOP/s against this machine's peak, replay memory.

    python -m bench.train_bench --out bench/results/train.json [--episodes N] [--no-peer] [--quick]

The headline trains the paper preset (150 UAVs, MLP 64x64, B 64, train_freq 4, 2 torch threads) with
``Trainer.run_episode``: acting, environment steps, replay and the gradient steps all included. One
warm-up episode first (learning starts once agents hold B experiences), then the median of the
measured episodes. ``learner.train_step`` is timed by a wrapper so that the GFLOP/s of the gradient
steps can be set against torch's own batched-matmul speed on the same shapes. The peer is
Stable-Baselines3 DQN (one agent, stub env) in a throwaway venv. Writes the JSON, a PNG beside it
(``train.png``) and prints a summary table.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from bench.common import finish, machine, run_peer, shared_dir, vm_kb
from services.aggregator.federated import AggregatorConfig
from services.train.trainer import TrainConfig, Trainer
from services.uav import qnet
from services.uav.dqn import DQNConfig

ROOT = Path(__file__).resolve().parents[1]
SB3_VENV = ROOT / "bench" / ".sb3-venv"
SB3_PINS = ("torch==2.13.0", "stable-baselines3")
THREADS = 2
PAPER_RUN = {"episodes": 1000, "steps": 300, "uavs": 150}
PEER_TARGET = 15.0  # issue 15: at least 15x SB3's agent-steps/s, learning included, same run
log = Console(stderr=True, log_path=False)


def train(scenario: str, uavs: int | None, episodes: int, seed: int = 0, world: dict | None = None,
          dqn_fields: dict | None = None) -> dict:
    """One warm-up episode, then ``episodes`` measured ones; train_step timed by a wrapper. ``world`` and
    ``dqn_fields`` add scenario and DQN fields (the recipe's look map, survey band and traffic shield)."""
    dqn = DQNConfig(hidden=(64, 64), batch_size=64, train_freq=4, **(dqn_fields or {}))
    overrides = {**({"uavs": uavs} if uavs else {}), **(world or {})}
    cfg = TrainConfig(scenario=scenario, overrides=overrides, episodes=episodes + 1,
                      seed=seed, threads=THREADS, dqn=dqn, aggregator=AggregatorConfig(name="fedavg", k=6))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        trainer = Trainer(cfg, Path(tmp))
        build_s = time.perf_counter() - t0
        learner = trainer.learner
        timing = {"seconds": 0.0, "updates": 0}
        inner = learner.train_step

        def timed_train_step() -> dict:
            before = learner.updates
            s = time.perf_counter()
            out = inner()
            timing["seconds"] += time.perf_counter() - s
            timing["updates"] += learner.updates - before  # only calls that took a gradient step
            return out

        learner.train_step = timed_train_step  # instance attribute: observe/end_episode call it
        A, B, sizes = learner.n_agents, dqn.batch_size, learner.sizes
        fps = qnet.flops_per_sample(sizes)
        passes = 1 + 1 + int(dqn.double) + 2  # online fwd, target fwd, (double: online fwd), backward ~ 2x
        flops_update, flops_act = A * B * fps * passes, A * fps
        runs = []
        for i in range(2 * episodes + 1):
            full = i > episodes
            if i == episodes + 1:
                _fill_replay(learner.replay)  # what every episode of a long run meets
            timing.update(seconds=0.0, updates=0)
            steps0 = learner.steps
            s = time.perf_counter()
            row = trainer.run_episode()
            wall = time.perf_counter() - s
            steps = learner.steps - steps0
            train_flops = timing["updates"] * flops_update
            total_flops = train_flops + steps * flops_act
            runs.append({"episode": row["episode"], "warmup": i == 0, "full_replay": full, "steps": steps,
                         "wall_s": wall,
                         "agent_steps_per_s": row["agent_steps_per_s"], "updates": timing["updates"],
                         "train_step_s": timing["seconds"], "train_share": timing["seconds"] / wall,
                         "train_gflops": train_flops / timing["seconds"] / 1e9 if timing["seconds"] else 0.0,
                         "overall_gflops": total_flops / wall / 1e9, "loadavg_1m": os.getloadavg()[0]})
            tag = " (warm-up)" if i == 0 else " (full replay)" if full else ""
            log.log(f"{scenario} episode {i}{tag}: "
                    f"{row['agent_steps_per_s']:,.0f} agent-steps/s, {timing['updates']} updates, "
                    f"train_step {timing['seconds']:.2f} of {wall:.2f} s, "
                    f"{runs[-1]['train_gflops']:.1f} GFLOP/s")
        tensors = [v for v in vars(learner.replay).values() if isinstance(v, torch.Tensor)]
        replay_bytes = sum(t.numel() * t.element_size() for t in tensors)
        rss = {"rss_mb": vm_kb("VmRSS") / 1024, "peak_rss_mb": vm_kb("VmHWM") / 1024}
    measured = [r for r in runs if not r["warmup"] and not r["full_replay"]]
    med = lambda key: float(statistics.median(r[key] for r in measured))  # noqa: E731
    full_runs = [r for r in runs if r["full_replay"]]
    full = {k: float(statistics.median(r[k] for r in full_runs))
            for k in ("agent_steps_per_s", "train_gflops")}
    return {"config": {"scenario": scenario, "uavs": A, "episodes_measured": episodes, "warmup_episodes": 1,
                       "world": dict(world or {}), "learner": {k: list(v) if isinstance(v, tuple) else v
                                                              for k, v in (dqn_fields or {}).items()},
                       "threads": THREADS, "hidden": list(dqn.hidden), "batch_size": B,
                       "train_freq": dqn.train_freq, "double": dqn.double, "layer_sizes": sizes,
                       "aggregator": "fedavg, k 6", "includes": "acting, env steps, replay, gradient steps"},
            "agent_steps_per_s": med("agent_steps_per_s"), "episodes": runs, "build_s": build_s,
            "full_replay": {**full, "note": "after filling every agent's two rings to capacity: random "
                                           "rows of a full 2.3 GB store cost more to gather"},
            "flops": {"per_sample_forward": fps, "per_gradient_step": flops_update,
                      "per_acting_step": flops_act,
                      "passes_per_gradient_step": passes,
                      "note": "agents * B * flops_per_sample * (online fwd + target fwd (+ online fwd if "
                              "double) + 2 for backward); acting: agents * flops_per_sample per step"},
            "train_gflops": med("train_gflops"), "overall_gflops": med("overall_gflops"),
            "train_share": med("train_share"),
            "replay": {"bytes": replay_bytes, "gb": replay_bytes / 1e9,
                       "tensors": {k: list(v.shape) for k, v in vars(learner.replay).items()
                                   if isinstance(v, torch.Tensor) and v.dim() > 1}},
            "process": rss}


def _fill_replay(replay) -> None:
    """Fill both rings of every agent to capacity with random transitions (no new allocation)."""
    g = torch.Generator().manual_seed(0)
    for t in (replay.obs, replay.next_obs):
        for a in range(t.shape[0]):
            t[a].uniform_(-1.0, 1.0, generator=g)
    replay.action.random_(0, 11, generator=g)
    replay.regular_size.fill_(replay.regular_capacity)
    replay.srmb_size.fill_(replay.srmb_capacity)


def _best_gflops(fn, flops: float, repeats: int, inner: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        s = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - s) / inner)
    return flops / best / 1e9


def peak(agents: int, batch: int, sizes: list[int], repeats: int = 5) -> dict:
    """Measured matmul GFLOP/s with the bench's thread count: baddbmm on the first layer's training
    shape ([A, B, D] x [A, D, h]) and a big square matmul; best of ``repeats``."""
    torch.set_num_threads(THREADS)
    g = torch.Generator().manual_seed(0)
    d, h = sizes[0], sizes[1]
    x, w, b = (torch.rand(agents, batch, d, generator=g), torch.rand(agents, d, h, generator=g),
               torch.rand(agents, 1, h, generator=g))
    out = torch.empty(agents, batch, h)
    bmm = _best_gflops(lambda: torch.baddbmm(b, x, w, out=out), 2 * agents * batch * d * h, repeats, 20)
    n = 2048
    m1, m2 = torch.rand(n, n, generator=g), torch.rand(n, n, generator=g)
    mm_out = torch.empty(n, n)
    square = _best_gflops(lambda: torch.mm(m1, m2, out=mm_out), 2 * n**3, repeats, 3)
    return {"threads": THREADS, "baddbmm_shape": [[agents, batch, d], [agents, d, h]],
            "baddbmm_gflops": bmm, "square_n": n, "square_gflops": square,
            "peak_gflops": max(bmm, square), "repeats": repeats}


def peer(obs: int, steps: int) -> dict:
    """Stable-Baselines3 DQN, one agent with the same network and settings: in the project's own venv
    (SB3 is pinned in requirements.lock, so both run on the same torch), else in a throwaway venv."""
    import importlib.util

    own = importlib.util.find_spec("stable_baselines3") is not None
    venv, pins = (Path(sys.prefix), ["requirements.lock"]) if own else (SB3_VENV, list(SB3_PINS))
    return run_peer(venv, pins, "stable_baselines3, torch", shared_dir() / "bench" / "peer_sb3.py",
                    ["--obs", str(obs), "--hidden", "64", "64", "--batch", "64", "--train-freq", "4",
                     "--threads", str(THREADS), "--steps", str(steps)], 1800)


def recipe(scenario: str) -> tuple[dict, dict]:
    """The shipped recipe's additions to the paper's method: the look map, the survey altitude only
    and the traffic shield (``dreus experiment looks``), as world and learner fields."""
    from services.experiments.levers import LOOK_WINDOW, kept

    return {"look_window": LOOK_WINDOW}, {**kept(scenario).dqn, "traffic": True}


def obs_size(scenario: str, uavs: int | None, world: dict | None = None) -> int:
    """The length of one UAV's observation (the network's input) on this preset, with ``world``'s fields."""
    from services.env.config import load_scenario
    from services.env.observe import ObsLayout

    return ObsLayout.of(load_scenario(scenario, **({"uavs": uavs} if uavs else {}), **(world or {}))).size


def bracket(peers: list[dict], ours: float) -> dict:
    """The peer's two runs (before and after ours) as one entry: its rate is their mean, the ratio
    ours / that mean, and ``ratio_range`` ours against each run alone (how much the load moved)."""
    done = [p["result"] for p in peers if "result" in p]
    if len(done) < len(peers):
        return next(p for p in peers if "result" not in p)
    rates = [r["agent_steps_per_s"] for r in done]
    mean = statistics.fmean(rates)
    return {**{k: v for k, v in peers[-1].items() if k != "result"},
            "result": {**done[-1], "agent_steps_per_s": mean}, "runs": rates,
            "ratio": ours / mean, "ratio_range": [ours / max(rates), ours / min(rates)],
            "ratio_note": "ours (150 agents, real env, learning) / SB3 (1 agent, stub env, learning) "
                          "agent-steps/s, same MLP, B and train_freq; "
                          + ("SB3 run before and after ours, its rate the mean of the two" if len(rates) > 1
                             else "SB3 run once, right after ours")}


def plot(report: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    h = report["headline"]
    names, rates = [f"DREUS\n{h['config']['uavs']} agents"], [h["agent_steps_per_s"]]
    sb3 = report["peer"].get("result")
    if sb3:
        names.append("SB3 DQN\n1 agent")
        rates.append(sb3["agent_steps_per_s"])
    left.bar(names, rates, color=["tab:blue", "tab:red"][:len(rates)])
    left.axhline(25_000, color="gray", ls="--", lw=1, label="target 25,000")
    left.set(ylabel="agent-steps/s (learning included)", title="Training throughput")
    p = report["peak"]
    labels = ["train_step\nachieved", "whole episode\nachieved", "baddbmm\npeak",
              f"{p['square_n']}^2 mm\npeak"]
    values = [h["train_gflops"], h["overall_gflops"], p["baddbmm_gflops"], p["square_gflops"]]
    right.bar(labels, values, color=["tab:blue", "tab:cyan", "tab:gray", "silver"])
    right.axhline(p["peak_gflops"] / 2, color="gray", ls="--", lw=1, label="half of peak")
    right.set(ylabel="GFLOP/s", title=f"GFLOP/s, {p['threads']} torch threads")
    for ax in (left, right):
        for bar in ax.patches:
            ax.annotate(f"{bar.get_height():,.0f}" if bar.get_height() >= 100 else f"{bar.get_height():.1f}",
                        (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center", va="bottom")
        ax.set_ylim(0, ax.get_ylim()[1] * 1.15)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(report: dict) -> Table:
    table = Table(title="DREUS training benchmark")
    for col in ("measurement", "value", "note"):
        table.add_column(col, justify="right" if col == "value" else "left")
    h, p, pr = report["headline"], report["peak"], report["projection"]
    c = h["config"]
    table.add_row(f"agent-steps/s, {c['scenario']}, {c['uavs']} UAVs", f"{h['agent_steps_per_s']:,.0f}",
                  f"median of {c['episodes_measured']} after 1 warm-up; learning included")
    table.add_row("  same, replay full", f"{h['full_replay']['agent_steps_per_s']:,.0f}",
                  f"{h['full_replay']['train_gflops']:.1f} GFLOP/s in train_step; what a long run sees")
    sb3 = report["peer"].get("result")
    if sb3:
        lo, hi = report["peer"].get("ratio_range", [report["peer"]["ratio"]] * 2)
        table.add_row("SB3 DQN, 1 agent, stub env", f"{sb3['agent_steps_per_s']:,.0f}",
                      f"ratio ours/SB3 = {report['peer']['ratio']:.1f} ({lo:.1f}-{hi:.1f} against "
                      "its runs before and after ours)")
    else:
        table.add_row("SB3 DQN", "-", report["peer"].get("error", report["peer"].get("skipped", ""))[:60])
    table.add_row("GFLOP/s in train_step", f"{h['train_gflops']:.1f}",
                  f"{h['train_share']:.0%} of episode time; {report['gflops_ratio']:.2f} of peak")
    table.add_row("GFLOP/s over whole episodes", f"{h['overall_gflops']:.1f}", "acting + training FLOPs")
    table.add_row("peak: baddbmm on training shape", f"{p['baddbmm_gflops']:.1f}",
                  " x ".join(str(s) for s in p["baddbmm_shape"]))
    table.add_row(f"peak: {p['square_n']}^2 matmul", f"{p['square_gflops']:.1f}", f"{p['threads']} threads")
    table.add_row("replay tensors", f"{h['replay']['gb']:.2f} GB", f"{c['uavs']} agents")
    table.add_row("process RSS", f"{h['process']['rss_mb']:,.0f} MB",
                  f"peak {h['process']['peak_rss_mb']:,.0f} MB")
    table.add_row("projected paper run", f"{pr['hours']:.2f} h", "projection, not measured: " + pr["formula"])
    r = report.get("recipe")
    if r:
        rp = r.get("peer", {})
        table.add_row("the recipe (look map, survey band, traffic shield)", f"{r['agent_steps_per_s']:,.0f}",
                      f"{r['config']['layer_sizes'][0]} inputs; "
                      + (f"ratio ours/SB3 = {rp['ratio']:.1f} (SB3 at {rp['result']['agent_steps_per_s']:,.0f})"
                         if "ratio" in rp else "no peer"))
    for name, ok in report["targets"].items():
        table.add_row(f"target {name}", "", {True: "met", False: "NOT met", None: "not measured"}[ok])
    return table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "train.json")
    p.add_argument("--episodes", type=int, default=3, help="measured episodes after the warm-up")
    p.add_argument("--peer-steps", type=int, default=20_000, help="SB3 environment steps")
    p.add_argument("--no-peer", action="store_true", help="skip the SB3 peer")
    p.add_argument("--quick", action="store_true", help="small scenario, 1 measured episode, no peer")
    a = p.parse_args(argv)
    t_start = time.perf_counter()
    scenario, uavs, episodes = ("small", None, 1) if a.quick else ("paper", 150, a.episodes)
    report: dict = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "quick": a.quick,
                    "machine": {**machine(), "torch": torch.__version__, "loadavg_1m": os.getloadavg()[0],
                                "note": "loadavg at start; other work on these cores slows every figure"}}
    with_peer = not (a.quick or a.no_peer)
    # the peer runs before and after ours: load on these cores drifts within minutes, and the ratio
    # against the mean of the two brackets drifts less than against one run
    peers = [peer(obs_size(scenario, uavs), a.peer_steps)] if with_peer else []
    log.log(f"headline: {scenario} preset, {uavs or 'preset'} UAVs, 1 warm-up + {episodes} episodes")
    h = report["headline"] = train(scenario, uavs, episodes)
    log.log("peak: baddbmm on the training shape and a square matmul")
    report["peak"] = peak(h["config"]["uavs"], h["config"]["batch_size"], h["config"]["layer_sizes"],
                          repeats=2 if a.quick else 5)
    report["gflops_ratio"] = h["train_gflops"] / report["peak"]["peak_gflops"]
    report["gflops_ratio_note"] = "train_step GFLOP/s / the larger of the two measured peaks"
    total = PAPER_RUN["episodes"] * PAPER_RUN["steps"] * PAPER_RUN["uavs"]
    seconds = total / h["agent_steps_per_s"]
    report["projection"] = {**PAPER_RUN, "seconds": seconds, "hours": seconds / 3600,
                            "formula": "1000 ep * 300 steps * 150 agents / headline agent-steps/s",
                            "note": "a projection from the headline rate, not a measured run; it leaves "
                                    "out checkpoints and aggregation rounds"}
    if not with_peer:
        report["peer"] = {"skipped": "--quick" if a.quick else "--no-peer"}
    else:
        peers.append(peer(h["config"]["layer_sizes"][0], a.peer_steps))
        report["peer"] = bracket(peers, h["agent_steps_per_s"])
        if "error" in report["peer"]:
            log.log(f"[yellow]peer not measured: {report['peer']['error'][:200]}")
    world, dqn_fields = recipe(scenario)
    # the peer again, on the recipe's longer observation, before and after it as for the headline
    recipe_peers = [peer(obs_size(scenario, uavs, world), a.peer_steps)] if with_peer else []
    log.log(f"recipe: the same with {world} and {dqn_fields}")
    r = report["recipe"] = train(scenario, uavs, episodes, world=world, dqn_fields=dqn_fields)
    if with_peer:
        recipe_peers.append(peer(r["config"]["layer_sizes"][0], a.peer_steps))
        report["recipe"]["peer"] = bracket(recipe_peers, r["agent_steps_per_s"])
    ratio = report["peer"].get("ratio")
    recipe_ratio = report["recipe"].get("peer", {}).get("ratio")
    report["targets"] = {
        "agent_steps_per_s >= 25,000": h["agent_steps_per_s"] >= 25_000,
        "agent_steps_per_s >= 25,000 with a full replay": h["full_replay"]["agent_steps_per_s"] >= 25_000,
        "train_step GFLOP/s >= half of peak": report["gflops_ratio"] >= 0.5,
        "replay < 4 GB": h["replay"]["bytes"] < 4e9,
        "projected paper run < 1 h": seconds < 3600,
        "faster than SB3 (ratio >= 1)": None if ratio is None else ratio >= 1.0,
        f"at least {PEER_TARGET:.0f}x SB3's agent-steps/s": None if ratio is None else ratio >= PEER_TARGET,
        f"the recipe at least {PEER_TARGET:.0f}x SB3's agent-steps/s":
            None if recipe_ratio is None else recipe_ratio >= PEER_TARGET,
    }
    report["targets_note"] = ("targets from the issue; in --quick mode they are judged on the small preset "
                              "and mean little")
    return finish(report, a.out, "train.png", plot, summary, t_start)


if __name__ == "__main__":
    sys.exit(main())
