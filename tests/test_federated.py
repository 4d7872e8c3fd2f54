"""Federated aggregation: FedAvg is the exact mean, FedSGD uses only its subset, FedMA undoes permutations."""

from __future__ import annotations

import pytest
import torch

from services.aggregator.federated import (
    Aggregator,
    AggregatorConfig,
    broadcast,
    fedavg,
    fedma,
    fedsgd,
    make_aggregator,
    stack,
    unstack,
)
from services.common.config import ConfigError

N_ACTIONS = 11
Net = dict[str, torch.Tensor]


def make_net(sizes: tuple[int, ...], seed: int, dtype: torch.dtype = torch.float32) -> Net:
    g = torch.Generator().manual_seed(seed)
    dims = (*sizes, N_ACTIONS)
    net = {}
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        net[f"w{i}"] = torch.randn(d_in, d_out, generator=g, dtype=dtype)
        net[f"b{i}"] = torch.randn(d_out, generator=g, dtype=dtype)
    return net


def make_swarm(n_agents: int, sizes: tuple[int, ...] = (5, 8, 6), seed: int = 0) -> Net:
    return stack([make_net(sizes, seed + a) for a in range(n_agents)])


def forward(net: Net, x: torch.Tensor) -> torch.Tensor:
    n = len(net) // 2
    for i in range(n):
        x = x @ net[f"w{i}"] + net[f"b{i}"]
        if i < n - 1:
            x = torch.relu(x)
    return x


def permute(net: Net, perms: list[torch.Tensor]) -> Net:
    """Reorder each hidden layer's units by perms[l], consistently through the next layer's rows."""
    out = {k: v.clone() for k, v in net.items()}
    for i, p in enumerate(perms):
        out[f"w{i}"], out[f"b{i}"] = out[f"w{i}"][:, p], out[f"b{i}"][p]
        out[f"w{i + 1}"] = out[f"w{i + 1}"][p, :]
    return out


def assert_same(a: Net, b: Net, atol: float = 1e-6) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=atol, rtol=1e-5, msg=k)


def copies(d: Net) -> Net:
    return {k: v.clone() for k, v in d.items()}


# --- stack / unstack / broadcast -------------------------------------------------------------------

def test_stack_unstack_broadcast_round_trip():
    nets = [make_net((5, 8, 6), s) for s in range(3)]
    stacked = stack(nets)
    assert stacked["w0"].shape == (3, 5, 8) and stacked["b2"].shape == (3, N_ACTIONS)
    for a, b in zip(unstack(stacked), nets, strict=True):
        assert_same(a, b, atol=0)
    copies_ = broadcast(nets[0], 4)
    assert copies_["w1"].shape == (4, 8, 6)
    for a in unstack(copies_):
        assert_same(a, nets[0], atol=0)
    copies_["w0"][1] += 1.0  # each agent owns its copy
    assert torch.equal(copies_["w0"][0], nets[0]["w0"])
    with pytest.raises(ValueError, match="keys"):
        stack([{"w0": torch.zeros(2, 2)}])


# --- FedAvg ----------------------------------------------------------------------------------------

def test_fedavg_of_identical_nets_is_that_net():
    net = make_net((5, 8, 6), 3)
    assert_same(fedavg(broadcast(net, 5)), net)


def test_fedavg_is_the_exact_and_weighted_mean():
    swarm = make_swarm(4)
    before = copies(swarm)
    nets = unstack(swarm)
    manual = {k: sum(n[k] for n in nets) / 4 for k in swarm}
    assert_same(fedavg(swarm), manual)
    counts = torch.tensor([1.0, 0.0, 3.0, 4.0])
    manual_w = {k: sum(c * n[k] for c, n in zip(counts, nets, strict=True)) / counts.sum() for k in swarm}
    assert_same(fedavg(swarm, counts), manual_w)
    assert not torch.allclose(fedavg(swarm, counts)["w0"], manual["w0"])  # weights matter
    assert_same(swarm, before, atol=0)  # inputs untouched


def test_fedavg_rejects_zero_or_bad_weights_and_keeps_dtype():
    swarm = make_swarm(3)
    with pytest.raises(ValueError, match="zero"):
        fedavg(swarm, torch.zeros(3))
    with pytest.raises(ValueError, match="expected 3"):
        fedavg(swarm, torch.ones(2))
    swarm64 = stack([make_net((4, 5), s, torch.float64) for s in range(2)])
    assert all(v.dtype == torch.float64 for v in fedavg(swarm64, torch.tensor([1, 2])).values())


# --- FedMA -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("sizes", [(5, 8), (5, 8, 6), (4, 7, 6, 5)])
def test_fedma_recovers_permuted_copies_and_fedavg_does_not(sizes):
    net = make_net(sizes, 7)
    g = torch.Generator().manual_seed(1)
    hidden = sizes[1:]
    # agent 0 is the reference and stays unpermuted; the others are shuffled copies
    perms = [[torch.arange(h) for h in hidden]] + [[torch.randperm(h, generator=g) for h in hidden]
                                                     for _ in range(4)]
    swarm = stack([permute(net, p) for p in perms])
    before = copies(swarm)
    x = torch.randn(32, sizes[0], generator=g)
    matched = fedma(swarm)
    assert_same(matched, net, atol=1e-5)
    torch.testing.assert_close(forward(matched, x), forward(net, x), atol=1e-4, rtol=1e-4)
    # the same copies averaged unit-by-unit lose the function: this is why FedMA exists
    gap = (forward(fedavg(swarm), x) - forward(net, x)).abs().max()
    assert gap > 0.1
    assert_same(swarm, before, atol=0)


def test_fedma_function_is_kept_when_every_agent_is_permuted_and_weighted():
    net = make_net((5, 8, 6), 11)
    g = torch.Generator().manual_seed(2)
    swarm = stack([permute(net, [torch.randperm(8, generator=g), torch.randperm(6, generator=g)])
                   for _ in range(5)])
    x = torch.randn(16, 5, generator=g)
    for kwargs in ({}, {"weights": torch.tensor([0.0, 1.0, 5.0, 2.0, 0.0])}, {"iterations": 3}):
        torch.testing.assert_close(forward(fedma(swarm, **kwargs), x), forward(net, x), atol=1e-4, rtol=1e-4)


def test_fedma_of_noisy_copies_is_close_to_the_original():
    net = make_net((5, 8, 6), 4)
    g = torch.Generator().manual_seed(3)
    nets = [permute(net, [torch.randperm(8, generator=g), torch.randperm(6, generator=g)]) for _ in range(6)]
    swarm = stack([{k: v + 0.01 * torch.randn(v.shape, generator=g) for k, v in n.items()} for n in nets])
    x = torch.randn(16, 5, generator=g)
    ref = forward(net, x)
    scale = ref.abs().max()
    ma_err = (forward(fedma(swarm, iterations=2), x) - ref).abs().max()
    avg_err = (forward(fedavg(swarm), x) - ref).abs().max()
    assert ma_err < 0.02 * scale and avg_err > 0.3 * scale


# --- FedSGD ----------------------------------------------------------------------------------------

# 0.07 * 100 is 7.000000000000001 in floating point: a naive ceil would pick 8
@pytest.mark.parametrize("fraction, n_agents, expected_n", [
    (0.3, 10, 3), (0.07, 100, 7), (0.01, 10, 1), (0.25, 10, 3), (1.0, 7, 7),
])
def test_fedsgd_steps_the_global_model_by_the_mean_gradient_of_its_subset(fraction, n_agents, expected_n):
    grads, previous = make_swarm(n_agents), make_net((5, 8, 6), 99)
    before = copies(grads)
    out, chosen = fedsgd(grads, previous, fraction, torch.Generator().manual_seed(5), lr=0.1)
    assert len(chosen) == expected_n and torch.equal(chosen, chosen.sort().values)
    manual = {k: previous[k] - 0.1 * sum(grads[k][a] for a in chosen.tolist()) / expected_n for k in grads}
    assert_same(out, manual, atol=1e-5)
    assert_same(grads, before, atol=0)
    # wild gradients of the agents not chosen change nothing, and the same seed picks the same subset
    wild = copies(grads)
    others = [a for a in range(n_agents) if a not in chosen.tolist()]
    for v in wild.values():
        v[others] = 1e6
    out2, chosen2 = fedsgd(wild, previous, fraction, torch.Generator().manual_seed(5), lr=0.1)
    assert torch.equal(chosen2, chosen)
    assert_same(out2, out, atol=1e-5)


def test_fedsgd_is_one_gradient_step_of_the_loss_the_clients_share():
    """On a quadratic loss sum_a |w - c_a|^2 / 2 over all clients, a full-fraction FedSGD round with the
    clients' exact gradients is one step of gradient descent on the mean loss: it moves towards the mean."""
    target = make_swarm(4, sizes=(3, 4))
    previous = make_net((3, 4), 50)
    grads = {k: previous[k].unsqueeze(0) - target[k] for k in target}  # d/dw of |w - c_a|^2 / 2
    out, chosen = fedsgd(grads, previous, 1.0, torch.Generator().manual_seed(0), lr=0.5)
    mean = fedavg(target)
    assert chosen.tolist() == [0, 1, 2, 3]
    assert_same(out, {k: previous[k] + 0.5 * (mean[k] - previous[k]) for k in mean}, atol=1e-5)
    full, _ = fedsgd(grads, previous, 1.0, torch.Generator().manual_seed(0), lr=1.0)
    assert_same(full, mean, atol=1e-5)


def test_fedsgd_subsets_vary_with_seed_and_need_a_fraction():
    grads, previous = make_swarm(10), make_net((5, 8, 6), 99)
    subsets = {tuple(fedsgd(grads, previous, 0.3, torch.Generator().manual_seed(s), lr=1.0)[1].tolist())
               for s in range(5)}
    assert len(subsets) > 1
    with pytest.raises(ValueError, match="fraction"):
        fedsgd(grads, previous, 0.0, torch.Generator(), lr=1.0)


# --- FedMA with retraining -----------------------------------------------------------------------------

def test_fedma_matches_layer_by_layer_and_retrains_above_the_frozen_layers():
    """The retrain hook is called once per hidden layer with the layers below frozen at the global ones;
    what it changes above them reaches the next matching, and the frozen layers come out as matched."""
    net = make_net((5, 8, 6), 7)
    g = torch.Generator().manual_seed(4)
    swarm = stack([net] + [permute(net, [torch.randperm(8, generator=g), torch.randperm(6, generator=g)])
                           for _ in range(2)])  # agent 0, the reference, unpermuted
    calls = []

    def retrain(current, frozen):
        calls.append(frozen)
        for layer in range(frozen):  # every agent holds the same, already matched, layer
            assert torch.equal(current[f"w{layer}"][0], current[f"w{layer}"][1])
        out = dict(current)
        out["w2"] = current["w2"] * 2.0  # "training" the output layer doubles it
        if frozen == 1:
            out["w0"] = current["w0"] + 100.0  # a frozen layer changed by mistake is not kept
        return out

    glob = fedma(swarm, retrain=retrain)
    assert calls == [1, 2]
    assert_same({k: glob[k] for k in ("w0", "b0", "w1", "b1")}, {k: net[k] for k in ("w0", "b0", "w1", "b1")},
                atol=1e-5)
    torch.testing.assert_close(glob["w2"], net["w2"] * 4.0, atol=1e-4, rtol=1e-5)


# --- config and strategies -------------------------------------------------------------------------

@pytest.mark.parametrize("field, value, message", [
    ("k", 0, r"^k: 0 is out of range \[1, "),
    ("name", "fedprox", r"^name: 'fedprox' is not one of"),
    ("fraction", 0.0, r"^fraction: 0.0 is out of range \(0, 1\]"),
    ("fraction", 1.5, r"^fraction: 1.5 is out of range"),
    ("fedma_iterations", 0, r"^fedma_iterations: 0 is out of range"),
    ("weighted", "yes", r"^weighted: expected bool"),
    ("seed", -1, r"^seed: -1 is out of range"),
])
def test_bad_config_values_name_the_field(field, value, message):
    with pytest.raises(ConfigError, match=message):
        AggregatorConfig(**{field: value})


def test_make_aggregator_returns_reproducible_strategies():
    assert make_aggregator(AggregatorConfig(name="none")) is None
    swarm = make_swarm(6)
    counts = torch.tensor([1.0, 2.0, 3.0, 0.0, 1.0, 1.0])
    previous = make_net((5, 8, 6), 99)
    for name in ("fedavg", "fedsgd", "fedma"):
        agg = make_aggregator(AggregatorConfig(name=name, weighted=True, fraction=1.0))
        assert isinstance(agg, Aggregator) and agg.name == name
        out = agg.aggregate(swarm, previous, counts)
        assert out["w0"].shape == (5, 8)
    with pytest.raises(ValueError, match="global model"):
        make_aggregator(AggregatorConfig(name="fedsgd")).aggregate(swarm, None, None)
    unweighted = make_aggregator(AggregatorConfig(weighted=False))
    assert_same(unweighted.aggregate(swarm, None, counts), fedavg(swarm))  # counts ignored
    a, b = (make_aggregator(AggregatorConfig(name="fedsgd", fraction=0.5, seed=3)) for _ in range(2))
    rounds_a = [a.aggregate(swarm, previous, None) for _ in range(3)]
    rounds_b = [b.aggregate(swarm, previous, None) for _ in range(3)]
    for ra, rb in zip(rounds_a, rounds_b, strict=True):
        assert_same(ra, rb, atol=0)


def test_a_strategy_loaded_from_another_s_state_continues_its_rounds_exactly():
    swarm, previous = make_swarm(10), make_net((5, 8, 6), 99)
    cfg = AggregatorConfig(name="fedsgd", fraction=0.3, seed=5)
    straight = make_aggregator(cfg)
    subsets = []
    for _ in range(4):
        straight.aggregate(swarm, previous, None)
        subsets.append(straight.last_chosen.tolist())
    first = make_aggregator(cfg)
    for _ in range(2):
        first.aggregate(swarm, previous, None)
    resumed = make_aggregator(AggregatorConfig(name="fedsgd", fraction=0.3, seed=0))  # another seed...
    resumed.load_state(first.state())  # ... overridden by the state
    later = []
    for _ in range(2):
        resumed.aggregate(swarm, previous, None)
        later.append(resumed.last_chosen.tolist())
    assert later == subsets[2:]
    for name in ("fedavg", "fedma"):  # nothing random in them: nothing to keep
        agg = make_aggregator(AggregatorConfig(name=name))
        assert agg.state() == {}
        agg.load_state({})


# --- pinned by the mutation run -------------------------------------------------------------------------

def test_every_refusal_says_what_is_wrong():
    from services.aggregator.federated import FedSGD, chosen_count, n_layers

    net = make_net((5, 8), 0)
    BAD_WEIGHTS = r"^weights: must be finite and non-negative$"  # noqa: N806
    cases = [
        (lambda: stack([]), r"^stack: need at least one model$"),
        (lambda: stack([net, {**net, "w9": net["w0"]}]), r"^stack: all models must have the same keys$"),
        (lambda: broadcast(net, 0), r"^broadcast: n_agents must be >= 1, got 0$"),
        (lambda: fedavg({**make_swarm(2, (5, 8)), "b1": torch.zeros(3, N_ACTIONS)}),
         r"^stacked model: inconsistent agent dimension \[2, 3\]$"),
        (lambda: fedavg(make_swarm(2), torch.tensor([1.0, float("nan")])), BAD_WEIGHTS),
        (lambda: fedavg(make_swarm(2), torch.tensor([2.0, -1.0])), BAD_WEIGHTS),
        (lambda: fedavg(make_swarm(2), torch.zeros(2)), r"^weights: total is zero, nothing to average$"),
        (lambda: fedma(make_swarm(2), iterations=0), r"^iterations: must be >= 1, got 0$"),
        (lambda: FedSGD(0.5).aggregate(make_swarm(2), None, None),
         r"^fedsgd: needs the global model the gradients were taken at$"),
        (lambda: chosen_count(1.5, 4), r"^fraction: 1.5 is out of range \(0, 1\]$"),
        (lambda: n_layers({"w0": net["w0"], "b0": net["b0"], "w2": net["w1"], "b2": net["b1"]}), r"^expected keys"),
    ]
    for call, message in cases:
        with pytest.raises(ValueError, match=message):
            call()


def test_one_layer_one_agent_and_a_swarm_of_one_are_models_like_any_other():
    from services.aggregator.federated import n_layers

    single = {"w0": torch.ones(5, N_ACTIONS), "b0": torch.zeros(N_ACTIONS)}
    assert n_layers(single) == 1
    assert_same(fedavg(stack([single])), single)
    assert broadcast(single, 1)["w0"].shape == (1, 5, N_ACTIONS)
    net = make_net((5, 8), 3)
    assert_same(unstack(stack([net]))[0], net)


def test_the_strategies_default_to_unweighted_one_shot_rounds():
    """What `FedAvg()`, `FedSGD(fraction)` and `FedMA()` do with no other argument, as documented:
    every UAV alike, FedSGD seeded 0 with the server's step 0.05, FedMA one matching iteration."""
    from services.aggregator.federated import FedAvg, FedMA, FedSGD

    swarm, previous = make_swarm(6), make_net((5, 8, 6), 99)
    counts = torch.tensor([5.0, 1.0, 2.0, 3.0, 4.0, 6.0])  # all different: any subset's weights are uneven
    assert_same(FedAvg().aggregate(swarm, None, counts), fedavg(swarm))
    expected, _ = fedsgd(swarm, previous, 0.5, torch.Generator().manual_seed(0), lr=0.05)
    assert_same(FedSGD(0.5).aggregate(swarm, previous, counts), expected, atol=0)
    assert_same(FedMA().aggregate(swarm, None, counts), fedma(swarm, iterations=1))
    assert not torch.allclose(fedma(swarm, iterations=1)["w1"], fedma(swarm, iterations=2)["w1"])
    assert_same(fedma(swarm), fedma(swarm, iterations=1), atol=0)


def test_weighted_strategies_use_the_weights_they_are_given():
    """With `weighted` each strategy is its function with the counts (and each differs from its
    unweighted self); make_aggregator hands every setting through (FedSGD's seed and server step)."""
    swarm, previous = make_swarm(6), make_net((5, 8, 6), 99)
    counts = torch.tensor([5.0, 1.0, 0.0, 2.0, 1.0, 3.0])
    cfg = dict(weighted=True, fraction=1.0, server_lr=0.3, seed=4, fedma_iterations=2)
    fedavg_w = make_aggregator(AggregatorConfig(name="fedavg", **cfg)).aggregate(swarm, None, counts)
    assert_same(fedavg_w, fedavg(swarm, counts))
    assert not torch.allclose(fedavg_w["w0"], fedavg(swarm)["w0"])
    fedsgd_w = make_aggregator(AggregatorConfig(name="fedsgd", **cfg)).aggregate(swarm, previous, counts)
    expected, _ = fedsgd(swarm, previous, 1.0, torch.Generator().manual_seed(4), lr=0.3, weights=counts)
    assert_same(fedsgd_w, expected, atol=0)
    unweighted, _ = fedsgd(swarm, previous, 1.0, torch.Generator().manual_seed(4), lr=0.3)
    assert not torch.allclose(fedsgd_w["w0"], unweighted["w0"])
    fedma_w = make_aggregator(AggregatorConfig(name="fedma", **cfg)).aggregate(swarm, None, counts)
    assert_same(fedma_w, fedma(swarm, counts, iterations=2))
    assert not torch.allclose(fedma_w["w2"], fedma(swarm, iterations=2)["w2"])


def test_fedsgd_weights_are_restricted_to_the_chosen_and_renormalised():
    swarm, previous = make_swarm(5), make_net((5, 8, 6), 99)
    counts = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    out, chosen = fedsgd(swarm, previous, 0.6, torch.Generator().manual_seed(2), lr=1.0, weights=counts)
    w = counts[chosen] / counts[chosen].sum()
    for k, v in swarm.items():
        manual = previous[k] - (v[chosen] * w.view(-1, *([1] * (v.dim() - 1)))).sum(0)
        torch.testing.assert_close(out[k], manual, atol=1e-6, rtol=1e-6)


def test_weighted_fedma_takes_the_heaviest_agent_as_reference_and_weighs_every_layer():
    """One-hot weights: the global model is exactly that agent's network (its own units are the
    reference, so nothing of it is permuted, and every mean, hidden and output, is its alone)."""
    swarm = make_swarm(4)
    glob = fedma(swarm, torch.tensor([0.0, 0.0, 1.0, 0.0]))
    assert_same(glob, unstack(swarm)[2], atol=1e-6)


def test_fedma_hands_retraining_the_matched_biases_and_the_class_passes_its_hook():
    from services.aggregator.federated import FedMA

    net = make_net((5, 8, 6), 7)
    swarm = stack([net, permute(net, [torch.randperm(8, generator=torch.Generator().manual_seed(1)),
                                      torch.arange(6)])])
    calls = []

    def retrain(current, frozen):
        calls.append(frozen)
        for layer in range(frozen):
            assert current[f"b{layer}"] is not None
            torch.testing.assert_close(current[f"b{layer}"][0], current[f"b{layer}"][1])
        return current

    FedMA().aggregate(swarm, None, None, retrain=retrain)
    assert calls == [1, 2]
