"""ParallelWorlds: worlds stepped in real worker processes through shared memory."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from services.common.actions import N_ACTIONS
from services.env.config import load_scenario
from services.env.vector import ParallelWorlds, split
from services.env.world import World


def test_split_is_even_and_never_empty():
    assert split(5, 2) == [3, 2] and split(1, 4) == [1] and split(8, 2) == [4, 4]


def test_workers_step_exactly_the_worlds_an_in_process_batch_would():
    cfg = load_scenario("tiny")
    rng = np.random.default_rng(0)
    actions = rng.integers(0, N_ACTIONS, (cfg.max_steps, 3 * cfg.uavs))
    with ParallelWorlds(cfg, n_envs=3, workers=2, seed=11) as pw:
        obs, _ = pw.reset(5)
        trace = [obs]
        for a in actions:
            obs, r, term, trunc, info = pw.step(a)
            trace.append(np.concatenate([obs.ravel(), r]))
        assert trunc.all() and not term.any()
        metrics = info["metrics"]
        assert len(metrics) == 3 and metrics == pw.all_metrics()
    # the same worlds in this process: worker w seeds World with child w of SeedSequence(11), reset(5 + w)
    seeds = np.random.SeedSequence(11).spawn(2)
    worlds = [World(cfg, seed=int(s.generate_state(1)[0]), n_envs=k)
              for s, k in zip(seeds, [2, 1], strict=True)]
    first = np.concatenate([w.reset(5 + i)[0] for i, w in enumerate(worlds)])
    np.testing.assert_array_equal(first, trace[0])
    for a, expected in zip(actions, trace[1:], strict=True):
        steps = [worlds[0].step(a[:2 * cfg.uavs]), worlds[1].step(a[2 * cfg.uavs:])]
        obs = np.concatenate([s[0] for s in steps]).ravel()
        got = np.concatenate([obs, np.concatenate([s[1] for s in steps])])
        np.testing.assert_array_equal(got, expected)
    assert [m["reward"] for m in metrics] == [worlds[0].metrics(0)["reward"], worlds[0].metrics(1)["reward"],
                                              worlds[1].metrics(0)["reward"]]


def test_a_killed_worker_is_reported_and_bad_actions_are_refused():
    cfg = load_scenario("tiny")
    pw = ParallelWorlds(cfg, n_envs=2, workers=2, seed=0)
    try:
        pw.reset(0)
        with pytest.raises(ValueError, match="out of range"):
            pw.step(np.full(pw.n_agents, 99))
        os.kill(pw._procs[1].pid, signal.SIGKILL)
        pw._procs[1].join(5)
        with pytest.raises(RuntimeError, match="died"):
            pw.step(np.zeros(pw.n_agents, dtype=int))
    finally:
        pw.close()
    assert pw._shm == {}
