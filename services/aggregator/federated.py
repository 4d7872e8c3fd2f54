"""Federated aggregation of the swarm's per-UAV Q-networks: FedAvg, FedSGD and FedMA.

Every function is pure: it takes a *stacked* swarm (``{"w0": [A, D, h1], "b0": [A, h1], ...,
"wL": [A, h, 11], "bL": [A, 11]}``, weights ``[in, out]``: ``y = x @ w + b``) and returns a *global*
model (same keys, no agent dimension) as new tensors of the input's dtype and device. Stacking lets
the learner run all agents in one batched matmul and makes aggregation a reduction over dim 0; the
price is one shared architecture, which the paper assumes anyway. The :class:`Aggregator` objects
are a small Strategy interface (as in Flower), called every K episodes by the learner and later by
the aggregator service.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from services.common.config import ConfigError, check, setting

Model = dict[str, Tensor]
NAMES = ("none", "fedavg", "fedsgd", "fedma")


def n_layers(model: Model) -> int:
    """The number of linear layers; refuses a dict that is not exactly ``w0, b0, ..., wL, bL``."""
    n = len(model) // 2
    if n == 0 or set(model) != {f"{p}{i}" for i in range(n) for p in "wb"}:
        raise ValueError(f"expected keys w0, b0, ..., w{{L}}, b{{L}}; got {sorted(model)}")
    return n


def stack(models: list[Model]) -> Model:
    """Stack per-agent models into one swarm dict (new tensors; agent order is list order)."""
    if not models:
        raise ValueError("stack: need at least one model")
    n_layers(models[0])
    if any(set(m) != set(models[0]) for m in models):
        raise ValueError("stack: all models must have the same keys")
    return {k: torch.stack([m[k] for m in models]) for k in models[0]}


def unstack(stacked: Model) -> list[Model]:
    """Split a swarm into per-agent models; cloned, so editing one cannot corrupt the swarm."""
    return [{k: v[a].clone() for k, v in stacked.items()} for a in range(_n_agents(stacked))]


def broadcast(global_model: Model, n_agents: int) -> Model:
    """Give every agent its own copy of the global model (what the learner loads after a round)."""
    n_layers(global_model)
    if n_agents < 1:
        raise ValueError(f"broadcast: n_agents must be >= 1, got {n_agents}")
    return {k: v.unsqueeze(0).repeat(n_agents, *([1] * v.dim())) for k, v in global_model.items()}


def _n_agents(stacked: Model) -> int:
    n_layers(stacked)  # validates the keys
    sizes = {v.shape[0] for v in stacked.values()}
    if len(sizes) != 1:
        raise ValueError(f"stacked model: inconsistent agent dimension {sorted(sizes)}")
    return sizes.pop()


def _normalise(weights: Tensor | None, n_agents: int) -> Tensor | None:
    """Weights as float64 summing to 1; zero total is an error, not a silent uniform fallback."""
    if weights is None:
        return None
    w = torch.as_tensor(weights).detach().cpu().to(torch.float64).reshape(-1)
    if w.numel() != n_agents:
        raise ValueError(f"weights: expected {n_agents} values, got {w.numel()}")
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
        raise ValueError("weights: must be finite and non-negative")
    total = float(w.sum())
    if total <= 0:
        raise ValueError("weights: total is zero, nothing to average")
    return w / total


def _mean(x: Tensor, w: Tensor | None) -> Tensor:
    """(Weighted) mean over dim 0, accumulated in x's dtype on x's device."""
    if w is None:
        return x.mean(0)
    return (x * w.to(device=x.device, dtype=x.dtype).view(-1, *([1] * (x.dim() - 1)))).sum(0)


def fedavg(stacked: Model, weights: Tensor | None = None) -> Model:
    """FedAvg: the (weighted) mean of every parameter over agents.

    Weights are e.g. experience counts since the last round, normalised here, so an agent that saw
    more of the world counts more; unweighted treats every UAV alike. Averaging ignores that hidden
    units of independently trained nets need not line up (see :func:`fedma`).
    """
    w = _normalise(weights, _n_agents(stacked))
    return {k: _mean(v, w) for k, v in stacked.items()}


def chosen_count(fraction: float, n_agents: int) -> int:
    """``ceil(fraction * A)``, at least 1; rounded first so 0.07 * 100 gives 7, not 8."""
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction: {fraction!r} is out of range (0, 1]")
    return max(1, min(n_agents, math.ceil(round(fraction * n_agents, 9))))


def choose(n_agents: int, fraction: float, generator: torch.Generator) -> Tensor:
    """FedSGD's round subset: ``chosen_count(fraction, A)`` agents drawn without replacement, sorted."""
    return torch.randperm(n_agents, generator=generator)[:chosen_count(fraction, n_agents)].sort().values


def fedsgd(gradients: Model, previous: Model, fraction: float, generator: torch.Generator,
           lr: float, weights: Tensor | None = None) -> tuple[Model, Tensor]:
    """FedSGD (McMahan et al. 2017): one server step ``previous - lr * mean gradient`` of a random subset.

    ``gradients`` are stacked per agent, each the gradient of that UAV's own loss *at the previous
    global model* on its own data. A fraction of the agents is drawn with ``generator`` (CPU, so a
    seeded run draws the same UAVs each round); their gradients are averaged (weighted by
    ``weights``, restricted to them and re-normalised) and applied as one SGD step of size ``lr``.
    Returns ``(new global, chosen agent indices, sorted)``. This is the rule FedAvg generalises: FedAvg
    lets each client take many local steps between rounds, FedSGD exactly one (McMahan's C, B = inf,
    E = 1), so with the same number of rounds it moves the model far less.
    """
    n_agents = _n_agents(gradients)
    chosen = choose(n_agents, fraction, generator)
    full = _normalise(weights, n_agents)  # validates length and sign before indexing
    w = None if full is None else _normalise(full[chosen], len(chosen))
    n_layers(previous)
    out = {k: previous[k] - lr * _mean(v[chosen.to(v.device)], w).to(previous[k].dtype)
           for k, v in gradients.items()}
    return out, chosen


def _units(w: Tensor, b: Tensor) -> Tensor:
    """Each hidden unit as one row: its incoming weight column followed by its bias."""
    return torch.cat([w.transpose(-1, -2), b.unsqueeze(-1)], dim=-1)


def _permute_layer(stacked: Model, layer: int, ref_w: Tensor, ref_b: Tensor) -> Model:
    """Permute every agent's units of hidden layer ``layer`` to line up with the reference units
    (Hungarian assignment on the squared distance of incoming weights and bias), and the rows of the
    next layer with them, so that each agent's function is unchanged."""
    w, b = stacked[f"w{layer}"], stacked[f"b{layer}"]
    ref, feats = _units(ref_w, ref_b).double(), _units(w, b).double()
    # cost[a, j, i]: squared distance between reference unit j and agent a's unit i
    cost = torch.cdist(ref.expand(feats.shape[0], -1, -1), feats).square().cpu().numpy()
    # scipy's Hungarian, one call per agent; col[j] = the agent's unit placed in slot j (imported here:
    # scipy.optimize costs every UAV process ~0.4 s of start-up, and only FedMA needs it)
    from scipy.optimize import linear_sum_assignment

    perm = torch.stack([torch.as_tensor(linear_sum_assignment(c)[1]) for c in cost]).to(w.device)
    nxt = stacked[f"w{layer + 1}"]
    out = dict(stacked)
    out[f"w{layer}"] = w.gather(2, perm.unsqueeze(1).expand(-1, w.shape[1], -1))
    out[f"b{layer}"] = b.gather(1, perm)
    out[f"w{layer + 1}"] = nxt.gather(1, perm.unsqueeze(-1).expand(-1, -1, nxt.shape[2]))
    return out


#: FedMA's local retraining: given the swarm with layers below ``frozen`` set to the global ones,
#: train the layers from ``frozen`` on on each UAV's own data and return the new swarm.
Retrain = Callable[[Model, int], Model]


def fedma(stacked: Model, weights: Tensor | None = None, iterations: int = 1,
          retrain: Retrain | None = None) -> Model:
    """FedMA (Wang et al., ICLR 2020): layer-wise matching of hidden units, then averaging.

    Hidden units of a net can be permuted without changing its function, so two agents that learnt
    the same features in different slots are destroyed by plain averaging. FedMA builds the global
    model one layer at a time: the agents' units of layer l are matched (Hungarian assignment on
    their incoming weights) to a reference and averaged into the global layer l; every agent then
    takes that layer, frozen, and ``retrain`` trains the layers above it on the agent's own data
    before layer l + 1 is matched; the output layer (actions, whose order is fixed) is averaged last.
    The reference of a layer is first the heaviest agent's units (agent 0 when unweighted), then, for
    each further iteration, the average just formed. Two simplifications, stated: the matching is
    the Hungarian on weight distances (the paper's BBP-MAP with a fixed number of global units), so
    layer sizes never grow; and with ``retrain=None`` no local training happens between layers
    (one-shot matching, what the aggregator service does).
    """
    if iterations < 1:
        raise ValueError(f"iterations: must be >= 1, got {iterations}")
    n_agents = _n_agents(stacked)
    w = _normalise(weights, n_agents)
    ref_agent = 0 if w is None else int(torch.argmax(w))
    n = n_layers(stacked)
    current, glob = dict(stacked), {}
    for layer in range(n - 1):
        ref_w, ref_b = current[f"w{layer}"][ref_agent], current[f"b{layer}"][ref_agent]
        for _ in range(iterations):
            current = _permute_layer(current, layer, ref_w, ref_b)
            ref_w, ref_b = _mean(current[f"w{layer}"], w), _mean(current[f"b{layer}"], w)
        glob[f"w{layer}"], glob[f"b{layer}"] = ref_w, ref_b
        current[f"w{layer}"] = ref_w.unsqueeze(0).expand(n_agents, *ref_w.shape).clone()
        current[f"b{layer}"] = ref_b.unsqueeze(0).expand(n_agents, *ref_b.shape).clone()
        if retrain is not None:
            current = {**retrain(current, layer + 1), **{k: current[k] for k in glob}}
    last = n - 1
    glob[f"w{last}"], glob[f"b{last}"] = _mean(current[f"w{last}"], w), _mean(current[f"b{last}"], w)
    return glob


@runtime_checkable
class Aggregator(Protocol):
    """The strategy the learner calls every K episodes; returns the new global model.

    ``inputs`` says what the agents send: ``"models"`` (their local networks) or ``"gradients"``
    (FedSGD: the gradient of each one's loss at the previous global model, on its own data).
    """
    name: str
    inputs: str

    def aggregate(self, stacked: Model, previous: Model | None, weights: Tensor | None) -> Model: ...

    def state(self) -> dict[str, Tensor]:
        """What a resumed strategy needs to continue exactly (its random draws); {} when stateless."""
        ...

    def load_state(self, state: dict[str, Tensor]) -> None: ...


class _Stateless:
    """For strategies whose rounds depend on their inputs alone."""

    def state(self) -> dict[str, Tensor]:
        return {}

    def load_state(self, state: dict[str, Tensor]) -> None:
        pass


class FedAvg(_Stateless):
    """:func:`fedavg`; ``weights`` are used only when ``weighted``."""
    name, inputs = "fedavg", "models"

    def __init__(self, weighted: bool = False) -> None:
        self.weighted = weighted

    def aggregate(self, stacked: Model, previous: Model | None, weights: Tensor | None) -> Model:
        return fedavg(stacked, weights if self.weighted else None)


class FedSGD:
    """:func:`fedsgd` with its own seeded generator; ``last_chosen`` records the latest subset.

    The agents train nothing locally: they fly the global model, and every round the chosen ones
    send the gradient of their loss at it. Before any global model exists (round 1 with agents that
    started apart) the mean of the agents' own models is the base the step is taken from.
    """
    name, inputs = "fedsgd", "gradients"

    def __init__(self, fraction: float, weighted: bool = False, seed: int = 0, lr: float = 0.05) -> None:
        chosen_count(fraction, 1)  # validate early
        self.fraction, self.weighted, self.lr = fraction, weighted, lr
        self.generator = torch.Generator().manual_seed(seed)
        self.last_chosen: Tensor | None = None

    def aggregate(self, stacked: Model, previous: Model | None, weights: Tensor | None) -> Model:
        if previous is None:
            raise ValueError("fedsgd: needs the global model the gradients were taken at")
        out, self.last_chosen = fedsgd(stacked, previous, self.fraction, self.generator, self.lr,
                                       weights if self.weighted else None)
        return out

    def state(self) -> dict[str, Tensor]:
        return {"generator": self.generator.get_state()}

    def load_state(self, state: dict[str, Tensor]) -> None:
        if state.get("generator") is not None:  # the subset draws continue, not restart
            self.generator.set_state(state["generator"])


class FedMA(_Stateless):
    """:func:`fedma` with a fixed number of matching iterations; the learner supplies ``retrain``."""
    name, inputs = "fedma", "models"

    def __init__(self, weighted: bool = False, iterations: int = 1) -> None:
        self.weighted, self.iterations = weighted, iterations

    def aggregate(self, stacked: Model, previous: Model | None, weights: Tensor | None,
                  retrain: Retrain | None = None) -> Model:
        return fedma(stacked, weights if self.weighted else None, self.iterations, retrain)


@dataclass(frozen=True)
class AggregatorConfig:
    """Which aggregation runs and how often; 'none' means independent DQNs (the paper's "DRL")."""

    name: str = setting("fedavg", choices=NAMES)
    k: int = setting(6, 1, 1_000_000, doc="K: aggregate every K episodes (6 best in the paper)")
    fraction: float = setting(0.5, 0.0, 1.0, doc="FedSGD: share of UAVs per round, in (0, 1]")
    weighted: bool = setting(False, doc="weight agents by their experience counts")
    fedma_iterations: int = setting(1, 1, 100)
    fedma_retrain: int = setting(20, 0, 1_000_000, doc="FedMA: local gradient steps after each matched "
                                 "layer, with the matched layers frozen (Wang et al. 2020)")
    server_lr: float = setting(0.05, 1e-9, 1e3, doc="FedSGD: the server's SGD step on the mean gradient")
    fedsgd_batches: int = setting(16, 1, 100_000, doc="FedSGD: minibatches of B in each UAV's gradient")
    seed: int = setting(0, 0, 2**63 - 1, doc="seeds FedSGD's subset draws")

    def __post_init__(self) -> None:
        check(self)
        if self.fraction <= 0:
            raise ConfigError(f"fraction: {self.fraction!r} is out of range (0, 1]")


def make_aggregator(cfg: AggregatorConfig) -> Aggregator | None:
    """The strategy for ``cfg``, or None for 'none' (the learner then skips aggregation)."""
    if cfg.name == "fedavg":
        return FedAvg(cfg.weighted)
    if cfg.name == "fedsgd":
        return FedSGD(cfg.fraction, cfg.weighted, cfg.seed, cfg.server_lr)
    if cfg.name == "fedma":
        return FedMA(cfg.weighted, cfg.fedma_iterations)
    return None
