"""Batches of worlds stepped in parallel worker processes, exchanging arrays through shared memory.

A ``World`` batch runs on one core. ``ParallelWorlds`` splits ``n_envs`` worlds over ``workers``
processes (EnvPool-style): each worker owns a ``World(config, n_envs=k)`` and steps it when told;
actions, observations, rewards and flags live in shared memory, so a step costs one small pipe
message per worker on top of the simulation itself. Use it when several seeds or scenarios run
at once; one world of a batch is the same code as a lone world.

Trade-offs: only the arrays cross processes on every step (``info`` carries ``t`` and, on the
last step of an episode, every world's metrics); worker ``w`` seeds its batch with child ``w``
of ``SeedSequence(seed)``, so the result depends on (seed, n_envs, workers) and is reproducible
for a given choice of them.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from multiprocessing import shared_memory
from typing import Any

import numpy as np

from services.common.actions import check_actions
from services.env.config import WorldConfig
from services.env.observe import ObsLayout
from services.env.world import World


def split(n_envs: int, workers: int) -> list[int]:
    """How many worlds each worker steps: as even as possible, none empty."""
    workers = min(workers, n_envs)
    return [n_envs // workers + (i < n_envs % workers) for i in range(workers)]


def _worker(conn: Any, cfg: WorldConfig, seed: np.random.SeedSequence, n_envs: int, first_agent: int,
            shm_names: dict[str, str], shapes: dict[str, tuple], dtypes: dict[str, str]) -> None:
    blocks = {k: shared_memory.SharedMemory(name=v) for k, v in shm_names.items()}
    arrays = {k: np.ndarray(shapes[k], dtype=dtypes[k], buffer=blocks[k].buf) for k in blocks}
    mine = slice(first_agent, first_agent + n_envs * cfg.uavs)
    world = World(cfg, seed=int(seed.generate_state(1)[0]), n_envs=n_envs, obs_buffer=arrays["obs"][mine])
    try:
        while True:
            cmd, arg = conn.recv()
            try:
                if cmd == "reset":
                    world.reset(arg)  # observations land in the shared buffer
                    arrays["truncated"][mine] = False
                    conn.send(("ok", None))
                elif cmd == "step":
                    _, rewards, _, truncated, info = world.step(arrays["actions"][mine])
                    arrays["rewards"][mine], arrays["truncated"][mine] = rewards, truncated
                    conn.send(("ok", world.all_metrics() if "metrics" in info else None))
                elif cmd == "metrics":
                    conn.send(("ok", world.all_metrics()))
                elif cmd == "close":
                    break
            except Exception as exc:  # reported to the caller, who raises it
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        for b in blocks.values():
            b.close()
        conn.close()


class ParallelWorlds:
    """``n_envs`` worlds of one config over ``workers`` processes; the array API of ``World``."""

    def __init__(self, config: WorldConfig, n_envs: int, workers: int = 2, seed: int | None = None,
                 copy: bool = True) -> None:
        """``copy=False`` returns the shared arrays themselves (no copy; overwritten by the next step)."""
        if not isinstance(n_envs, int) or n_envs < 1 or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"n_envs, workers: expected positive integers, got {n_envs!r}, {workers!r}")
        self.cfg, self.n_envs, self.copy = config, n_envs, copy
        self.counts = split(n_envs, workers)
        self.n_agents = n_envs * config.uavs
        layout = ObsLayout.of(config)
        shapes = {"actions": (self.n_agents,), "obs": (self.n_agents, layout.size),
                  "rewards": (self.n_agents,), "truncated": (self.n_agents,)}
        dtypes = {"actions": "int64", "obs": "float32", "rewards": "float64", "truncated": "bool"}
        self._shm = {k: shared_memory.SharedMemory(create=True, size=max(1, int(np.prod(s)) *
                                                                         np.dtype(dtypes[k]).itemsize))
                     for k, s in shapes.items()}
        self._arrays = {k: np.ndarray(shapes[k], dtype=dtypes[k], buffer=self._shm[k].buf) for k in shapes}
        ctx = mp.get_context("spawn")  # no fork: safe beside threads (torch, zenoh) in the parent
        seeds = np.random.SeedSequence(seed).spawn(len(self.counts))
        self._conns, self._procs = [], []
        first = 0
        for count, s in zip(self.counts, seeds, strict=True):
            parent, child = ctx.Pipe()
            names = {k: v.name for k, v in self._shm.items()}
            proc = ctx.Process(target=_worker, daemon=True,
                               args=(child, config, s, count, first, names, shapes, dtypes))
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
            first += count * config.uavs
        self.t = -1

    def _call(self, cmd: str, args: list[Any] | None = None) -> list[Any]:
        """Send a command to every worker (with its own argument), then gather the replies."""
        try:
            for w, conn in enumerate(self._conns):
                conn.send((cmd, None if args is None else args[w]))
            replies = [conn.recv() for conn in self._conns]
        except (EOFError, OSError):
            dead = [f"{p.pid} (exit code {p.exitcode})" for p in self._procs if not p.is_alive()]
            raise RuntimeError(f"world worker died: {', '.join(dead) or 'connection lost'}") from None
        for (status, value), proc in zip(replies, self._procs, strict=True):
            if status == "error":
                raise RuntimeError(f"world worker {proc.pid}: {value}")
        return [value for _, value in replies]

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """Reset every world; worker w gets ``seed + w`` (or the next episode of its sequence)."""
        self._call("reset", [None if seed is None else seed + w for w in range(len(self._conns))])
        self.t = 0
        return (self._arrays["obs"].copy() if self.copy else self._arrays["obs"]), {"t": 0}

    def step(self, actions: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        self._arrays["actions"][:] = check_actions(actions, self.n_agents)
        replies = self._call("step")
        self.t += 1
        info: dict[str, Any] = {"t": self.t}
        if replies[0] is not None:
            info["metrics"] = [m for r in replies for m in r]
        a = {k: v.copy() for k, v in self._arrays.items()} if self.copy else self._arrays
        return a["obs"], a["rewards"], np.zeros(self.n_agents, dtype=bool), a["truncated"], info

    def all_metrics(self) -> list[dict]:
        return [m for r in self._call("metrics") for m in r]

    def close(self) -> None:
        for conn in self._conns:
            with contextlib.suppress(OSError):  # a dead worker's pipe is broken
                conn.send(("close", None))
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
        for shm in self._shm.values():
            shm.close()
            shm.unlink()
        self._conns, self._procs, self._shm = [], [], {}

    def __enter__(self) -> ParallelWorlds:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
