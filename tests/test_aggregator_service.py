"""The aggregator service as a real process on a real router: quorum, deadline, restart, shutdown."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from contextlib import ExitStack

import pytest
import torch
import zenoh
from conftest import subscribed, wait_for

from services.aggregator import federated
from services.aggregator.federated import AggregatorConfig
from services.aggregator.service import AggregatorService, AggregatorServiceConfig
from services.common import codec
from services.common.bus import Bus, BusConfig, zenoh_config
from services.common.config import ConfigError

D, H = 12, 8


@pytest.fixture(scope="module")
def router(module_router: str) -> str:
    return module_router


def bus(endpoint: str, mission: str, role: str, ident: int | str = 0) -> Bus:
    return Bus(BusConfig(mission=mission, connect=(endpoint,), wait_s=5.0), role, ident)


def model(seed: int) -> dict[str, torch.Tensor]:
    """A small Q-network in the real layout: D inputs, one hidden layer of H, 11 actions."""
    g = torch.Generator().manual_seed(seed)
    shapes = {"w0": (D, H), "b0": (H,), "w1": (H, 11), "b1": (11,)}
    return {k: torch.randn(s, generator=g) for k, s in shapes.items()}


def send(uav: Bus, rnd: int, uav_id: int, m: dict[str, torch.Tensor], experience: float = 1.0) -> None:
    uav.publish(uav.keys.fl_local(uav_id), codec.LocalModel(
        round=rnd, uav_id=uav_id, experience=experience, tensors=codec.tensors_to_msgs(m)))


def close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.allclose(a[k], b[k]) for k in a)


class Aggregator:
    """``python -m services.aggregator.service`` as a child process, waited for until subscribed."""

    def __init__(self, endpoint: str, mission: str, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.aggregator.service", "--router", endpoint, "--mission", mission,
             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.ready = json.loads(self.proc.stdout.readline())
        with zenoh.open(zenoh_config(BusConfig(mission=mission, connect=(endpoint,)))) as session:
            assert subscribed(session, f"dreus/{mission}/fl/local/0"), "the aggregator's subscription"

    def terminate(self) -> list[dict]:
        """SIGTERM; asserts a clean exit (code 0) and returns the structured log lines."""
        self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=60)
        assert self.proc.returncode == 0, err
        return [json.loads(line) for line in err.splitlines() if line.startswith("{")]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.communicate(timeout=10)


class Globals:
    """Every GlobalModel seen on the mission, by arrival."""

    def __init__(self, b: Bus) -> None:
        self.got: list[tuple[float, int, dict[str, torch.Tensor]]] = []
        self._lock = threading.Lock()
        b.subscribe(b.keys.fl_global, codec.GlobalModel, self._on)

    def _on(self, key: str, msg: codec.GlobalModel) -> None:
        with self._lock:
            self.got.append((time.monotonic(), msg.round, codec.msgs_to_tensors(msg.tensors)))

    def of_round(self, r: int) -> list[tuple[float, dict[str, torch.Tensor]]]:
        with self._lock:
            return [(t, m) for t, rr, m in self.got if rr == r]

    def rounds(self) -> set[int]:
        with self._lock:
            return {r for _, r, _ in self.got}

    def clear(self) -> None:
        with self._lock:
            self.got.clear()


def test_a_round_of_three_uavs_gives_their_fedavg_at_quorum(router):
    with ExitStack() as stack:
        uavs = [stack.enter_context(bus(router, "agg1", "uav", i)) for i in range(3)]
        glob = Globals(stack.enter_context(bus(router, "agg1", "watch")))
        agg = Aggregator(router, "agg1", "--quorum", "0", "--deadline", "20")  # quorum = UAVs alive
        stack.callback(agg.kill)
        locals_ = [model(i) for i in range(3)]
        for i, u in enumerate(uavs):
            send(u, 1, i, locals_[i])
            time.sleep(0.25)  # spread out, so that a round closed too early shows
        assert wait_for(lambda: glob.of_round(1), timeout=30.0), "no global model"
        _, g = glob.of_round(1)[0]
        assert close(g, federated.fedavg(federated.stack(locals_)))
        done = [e for e in agg.terminate() if e["msg"] == "round aggregated"]
        assert [(e["round"], e["uavs"], e["trigger"]) for e in done] == [(1, [0, 1, 2], "quorum")]


def test_the_deadline_aggregates_what_arrived(router):
    with ExitStack() as stack:
        uavs = [stack.enter_context(bus(router, "agg2", "uav", i)) for i in range(2)]
        glob = Globals(stack.enter_context(bus(router, "agg2", "watch")))
        agg = Aggregator(router, "agg2", "--quorum", "3", "--deadline", "1")
        stack.callback(agg.kill)
        locals_ = [model(10 + i) for i in range(2)]
        sent = time.monotonic()
        for i, u in enumerate(uavs):
            send(u, 1, i, locals_[i])
        assert wait_for(lambda: glob.of_round(1), timeout=5.0)
        t, g = glob.of_round(1)[0]
        assert t - sent >= 0.9, "aggregated at the deadline, not before (quorum 3)"
        assert close(g, federated.fedavg(federated.stack(locals_)))
        done = [e for e in agg.terminate() if e["msg"] == "round aggregated"]
        assert [(e["n"], e["trigger"]) for e in done] == [(2, "deadline")]


def test_a_restarted_aggregator_resumes_its_round_and_global(router, tmp_path):
    state = str(tmp_path / "agg" / "state.pt")
    args = ("--quorum", "2", "--deadline", "20", "--republish", "0.5", "--state", state)
    with ExitStack() as stack:
        uavs = [stack.enter_context(bus(router, "agg3", "uav", i)) for i in range(2)]
        glob = Globals(stack.enter_context(bus(router, "agg3", "watch")))
        first = Aggregator(router, "agg3", *args)
        stack.callback(first.kill)
        assert first.ready["round"] == 0
        r1 = [model(20 + i) for i in range(2)]
        for i, u in enumerate(uavs):
            send(u, 1, i, r1[i])
        assert wait_for(lambda: glob.of_round(1))
        g1 = glob.of_round(1)[0][1]
        first.kill()  # SIGKILL: nothing is flushed on the way out

        glob.clear()
        second = Aggregator(router, "agg3", *args)
        stack.callback(second.kill)
        assert second.ready["round"] == 1
        assert wait_for(lambda: glob.of_round(1)), "the restored global is republished"
        assert all(torch.equal(g1[k], glob.of_round(1)[0][1][k]) for k in g1)

        for i, u in enumerate(uavs):  # a full quorum, but round 1 is done: stale, even for the new process
            send(u, 1, i, model(90 + i))
        r2 = [model(30 + i) for i in range(2)]
        for i, u in enumerate(uavs):  # each UAV's messages arrive in order: round 2 closes after the stale ones
            send(u, 2, i, r2[i])
        assert wait_for(lambda: glob.of_round(2))
        assert glob.rounds() == {1, 2}
        assert all(close(g, g1) for _, g in glob.of_round(1)), "round 1 was not aggregated again"
        assert close(glob.of_round(2)[0][1], federated.fedavg(federated.stack(r2)))
        stopped = [e for e in second.terminate() if e["msg"] == "stopped"][0]
        assert (stopped["stale"], stopped["rounds"], stopped["last_round"]) == (2, 1, 2)


def test_sigterm_ends_the_process_cleanly(router):
    agg = Aggregator(router, "agg4")
    try:
        assert agg.ready == {"aggregator": "fedavg", "round": 0}
        assert [e["msg"] for e in agg.terminate()][-1] == "stopped"
    finally:
        agg.kill()


@pytest.mark.parametrize("kw, needle", [
    ({"quorum": -1}, r"^quorum: -1 is out of range"),
    ({"deadline_s": 0.0}, r"^deadline_s: 0.0 must be > 0"),
    ({"republish_s": -1.0}, r"^republish_s: "),
    ({"aggregator": AggregatorConfig(name="none")}, r"^aggregator: 'none' needs no aggregator service"),
])
def test_bad_configuration_names_the_field(kw, needle):
    with pytest.raises(ConfigError, match=needle):
        AggregatorServiceConfig(**kw)


@pytest.mark.parametrize("args, needle", [
    (["--quorum", "-1"], "quorum: -1"), (["--aggregator", "none"], "aggregator: 'none'"),
])
def test_the_cli_refuses_bad_values_in_one_line(args, needle):
    out = subprocess.run([sys.executable, "-m", "services.aggregator.service", "--router", "tcp/127.0.0.1:9",
                          *args], capture_output=True, text=True, timeout=30)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert lines[0].startswith("dreus: error: ") and needle in lines[0]


def local_msg(rnd: int, uav_id: int, m: dict[str, torch.Tensor], experience: float = 1.0) -> codec.LocalModel:
    return codec.LocalModel(round=rnd, uav_id=uav_id, experience=experience, tensors=codec.tensors_to_msgs(m))


def test_weights_layouts_and_state_in_process(tmp_path):
    """Without a bus: experience weights, a misshapen model refused, FedSGD's draws resumed from the state."""
    state = str(tmp_path / "s.pt")
    cfg = AggregatorServiceConfig(aggregator=AggregatorConfig(name="fedavg", weighted=True), quorum=2,
                                  state_path=state)
    svc = AggregatorService(cfg)
    a, b = model(1), model(2)
    svc.on_local("k", local_msg(1, 0, a, experience=3.0))
    svc.on_local("k", local_msg(1, 1, {**b, "b1": torch.zeros(12)}))  # wrong shape: refused
    svc.step()
    assert svc.stats()["last_round"] == 0 and svc.stats()["rejected"] == 1
    svc.on_local("k", local_msg(1, 1, b, experience=1.0))
    svc.step()
    assert close(svc.global_model, federated.fedavg(federated.stack([a, b]), torch.tensor([3.0, 1.0])))
    svc.on_local("k", local_msg(1, 0, a))
    assert svc.stats() == {"rounds": 1, "received": 4, "stale": 1, "rejected": 1, "failed": 0, "last_round": 1}

    def rounds(svc: AggregatorService, rs: range) -> list[list[int]]:
        chosen = []
        for r in rs:
            for i in range(8):  # gradients; the first round also says where they were taken
                at = {f"at:{k}": v for k, v in model(0).items()} if r == 1 else {}
                svc.on_local("k", local_msg(r, i, {**model(10 * r + i), **at}))
            svc.step()
            chosen.append(svc.strategy.last_chosen.tolist())
        return chosen

    def sgd(path: str) -> AggregatorService:
        agg = AggregatorConfig(name="fedsgd", fraction=0.25, seed=7)
        return AggregatorService(AggregatorServiceConfig(aggregator=agg, quorum=8, state_path=path))

    straight = rounds(sgd(str(tmp_path / "a.pt")), range(1, 5))
    assert rounds(sgd(str(tmp_path / "b.pt")), range(1, 3)) == straight[:2]
    resumed = sgd(str(tmp_path / "b.pt"))
    assert resumed.last_round == 2 and resumed.global_round == 2
    assert rounds(resumed, range(3, 5)) == straight[2:], "FedSGD's draws continue after a restart"


def test_a_state_left_by_another_mission_is_not_resumed(tmp_path):
    """A folder reused for a new mission (the README's two chaos runs share runs/chaos/faulted): the
    old mission's round 2 and its networks, of another scenario's size, must not reach the new swarm."""
    state = str(tmp_path / "agg.pt")
    cfg = AggregatorServiceConfig(aggregator=AggregatorConfig(name="fedavg"), quorum=2, state_path=state)
    first = AggregatorService(cfg, mission="chaos-lossy-radio-0")
    for i in range(2):
        first.on_local("k", local_msg(1, i, model(i)))
    first.step()
    assert first.stats()["last_round"] == 1
    assert AggregatorService(cfg, mission="chaos-lossy-radio-0").last_round == 1  # the same mission resumes
    fresh = AggregatorService(cfg, mission="chaos-collapsed-0")
    assert fresh.last_round == 0 and fresh.global_model is None
