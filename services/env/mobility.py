"""Survivor mobility on the ground plane: truncated power-law flights and pauses, per disaster type.

The model is the "Levy walk" form used for human mobility (Gonzalez et al. 2008; Wang & Taylor 2016
for disasters): a flight length ``dr`` follows P(dr) ~ (dr + dr0)^-beta * exp(-dr / kappa) on
[dr_min, dr_max], a pause ``t`` the same form with its own (alpha, t0, tau) on [pause_min,
pause_max], and a share of survivors is trapped (never moves). The parameters are data
(``mobility_params.yaml``, or a file fitted by :mod:`services.env.mobility_fit`).

The core (:class:`SurvivorMobility`) is pure numpy and does no I/O; the world steps it thousands
of times a second, so ``step`` gathers the walkers, moves and checks them with a fixed couple of
dozen array operations and scatters them back; random draws are made in batches ahead of use, all
from the generator it was given.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from services.common.config import ConfigError, check, read_yaml, setting
from services.common.files import atomic_path

DISASTER_TYPES = ("typhoon", "earthquake", "winter_storm", "thunderstorm", "wildfire")
DEFAULT_PARAMS_PATH = Path(__file__).with_name("mobility_params.yaml")

# Wang & Taylor (2016) event names, then generic keywords, -> disaster type. Matched on the event
# name lower-cased with everything but letters and digits removed, by substring ("Typhoon Wipha").
EVENT_TYPES: dict[str, str] = {
    "wipha": "typhoon", "halong": "typhoon", "kalmaegi": "typhoon", "rammasun": "typhoon",
    "manila": "typhoon",
    "bohol": "earthquake", "iquique": "earthquake", "napa": "earthquake",
    "norfolk": "winter_storm", "hamburg": "winter_storm", "atlanta": "winter_storm",
    "phoenix": "thunderstorm", "detroit": "thunderstorm", "baltimore": "thunderstorm",
    "australia1": "wildfire", "australia2": "wildfire", "australia": "wildfire",
    "typhoon": "typhoon", "hurricane": "typhoon", "earthquake": "earthquake", "quake": "earthquake",
    "winterstorm": "winter_storm", "snowstorm": "winter_storm", "blizzard": "winter_storm",
    "thunderstorm": "thunderstorm", "wildfire": "wildfire", "bushfire": "wildfire",
}


class MobilityDataError(ConfigError):
    """A mobility data file cannot be used; the message names the file, row and column.

    A :class:`ConfigError`, hence a ValueError: the CLI reports it in one line with exit code 2."""


def disaster_type_of(event: str) -> str | None:
    """The disaster type of a Wang & Taylor event name, or None when no known name or keyword matches."""
    key = re.sub(r"[^a-z0-9]", "", str(event).lower())
    for name, kind in EVENT_TYPES.items():
        if name in key:
            return kind
    return None


_POS = 1e-9  # smallest allowed value of the strictly positive fields


@dataclass(frozen=True)
class MobilityParams:
    """One disaster type's mobility: flight law (metres), pause law (seconds), trapped share, speed."""

    beta: float = setting(dataclasses.MISSING, _POS, 10.0, doc="flight power-law exponent")
    dr0_m: float = setting(dataclasses.MISSING, 0.0, 1e9, doc="flight offset dr0")
    kappa_m: float = setting(dataclasses.MISSING, _POS, 1e12, doc="flight exponential cutoff")
    dr_min_m: float = setting(dataclasses.MISSING, _POS, 1e8)
    dr_max_m: float = setting(dataclasses.MISSING, _POS, 1e8)
    pause_alpha: float = setting(dataclasses.MISSING, _POS, 10.0, doc="pause power-law exponent")
    pause_t0_s: float = setting(dataclasses.MISSING, 0.0, 1e9, doc="pause offset t0")
    pause_tau_s: float = setting(dataclasses.MISSING, _POS, 1e12, doc="pause exponential cutoff")
    pause_min_s: float = setting(dataclasses.MISSING, _POS, 1e9)
    pause_max_s: float = setting(dataclasses.MISSING, _POS, 1e9)
    trapped_share: float = setting(dataclasses.MISSING, 0.0, 1.0)
    speed_mps: float = setting(dataclasses.MISSING, _POS, 50.0, doc="walking speed (not measured)")

    def __post_init__(self) -> None:
        check(self)
        if self.dr_min_m >= self.dr_max_m:
            raise ConfigError(f"dr_max_m: must exceed dr_min_m ({self.dr_min_m}), got {self.dr_max_m}")
        if self.pause_min_s >= self.pause_max_s:
            raise ConfigError(f"pause_max_s: must exceed pause_min_s ({self.pause_min_s}), "
                              f"got {self.pause_max_s}")


FIELDS = tuple(f.name for f in dataclasses.fields(MobilityParams))


def load_mobility_params(path: str | Path | None = None) -> dict[str, MobilityParams]:
    """Read a parameter file: a ``provenance`` text plus one section per disaster type.

    None or '' reads the shipped ``mobility_params.yaml`` next to this module. Every type and every
    field must be present (a fitted file that lacked a type gets the shipped values written in by
    the fitter), so the world never falls back silently; a bad file raises :class:`ConfigError` (a
    ValueError) naming the file, the disaster type and the field.
    """
    path = Path(path) if path else DEFAULT_PARAMS_PATH
    data = read_yaml(path)
    unknown = sorted(set(data) - set(DISASTER_TYPES) - {"provenance"})
    if unknown:
        raise ConfigError(f"{path}: {unknown[0]}: unknown section (known: provenance, "
                          f"{', '.join(DISASTER_TYPES)})")
    if not isinstance(data.get("provenance"), str) or not data["provenance"].strip():
        raise ConfigError(f"{path}: provenance: missing (say where the values come from)")
    out = {}
    for kind in DISASTER_TYPES:
        section = data.get(kind)
        if not isinstance(section, dict):
            raise ConfigError(f"{path}: {kind}: missing section (expected a mapping of field: value)")
        bad = sorted(set(section) - set(FIELDS))
        if bad:
            raise ConfigError(f"{path}: {kind}.{bad[0]}: unknown field (known: {', '.join(FIELDS)})")
        values: dict[str, Any] = {}
        for name in FIELDS:
            if name not in section:
                raise ConfigError(f"{path}: {kind}.{name}: missing")
            value = section[name]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{path}: {kind}.{name}: expected a number, got {value!r}")
            values[name] = float(value)
        try:
            out[kind] = MobilityParams(**values)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {kind}.{exc}") from None
    return out


class _BlockDumper(yaml.SafeDumper):
    """Writes multi-line strings (the provenance) as readable literal blocks."""


_BlockDumper.add_representer(
    str, lambda d, s: d.represent_scalar("tag:yaml.org,2002:str", s, style="|" if "\n" in s else None))


def write_mobility_params(path: str | Path, params: dict[str, MobilityParams], provenance: str) -> None:
    """Write a file that :func:`load_mobility_params` reads back exactly (atomic replace)."""
    if not provenance.strip():
        raise ValueError("provenance: say where the values come from")
    data: dict[str, Any] = {"provenance": provenance.strip() + "\n"}
    for kind in DISASTER_TYPES:
        if kind not in params:
            raise ValueError(f"{kind}: missing from the parameters to write")
        data[kind] = {name: float(getattr(params[kind], name)) for name in FIELDS}
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        yaml.dump(data, fh, Dumper=_BlockDumper, sort_keys=False, width=100)


class TruncatedPowerLaw:
    """P(x) ~ x^weight_power * (x + offset)^-exponent * exp(-x / cutoff) on [lo, hi], tabulated.

    The CDF is integrated once by the trapezoid rule on a log-spaced grid (the density spans decades,
    so log spacing puts the points where the mass is) and inverted with ``np.interp`` in log x:
    sampling costs one interpolation per draw instead of a root search, at a relative CDF error far
    below what a few thousand draws can detect. ``weight_power=1`` gives the length-biased law, used
    to draw the remaining part of the pause a survivor is in at time 0.
    """

    def __init__(self, exponent: float, offset: float, cutoff: float, lo: float, hi: float,
                 points: int = 1024, weight_power: float = 0.0) -> None:
        if not 0 < lo < hi:
            raise ValueError(f"bounds: need 0 < lo < hi, got [{lo}, {hi}]")
        self.lo, self.hi = float(lo), float(hi)
        u = np.linspace(np.log(lo), np.log(hi), points)  # u = log x
        x = np.exp(u)
        # log of the density in u (dx = x du), shifted by its maximum so nothing underflows to 0
        g = (1.0 + weight_power) * u - exponent * np.log(x + offset) - x / cutoff
        w = np.exp(g - g.max())
        cdf = np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(u))))
        self._u, self._cdf = u, cdf / cdf[-1]

    def ppf(self, q: np.ndarray) -> np.ndarray:
        """Quantile function: q in [0, 1] -> x in [lo, hi]."""
        return np.exp(np.interp(q, self._cdf, self._u))

    def cdf(self, x: np.ndarray) -> np.ndarray:
        """The tabulated CDF at x (0 below lo, 1 above hi)."""
        return np.interp(np.log(np.clip(x, self.lo, self.hi)), self._u, self._cdf)

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        return self.ppf(rng.random(size))


@functools.lru_cache(maxsize=64)
def _laws(p: MobilityParams) -> tuple[TruncatedPowerLaw, TruncatedPowerLaw, TruncatedPowerLaw]:
    """Flight, pause and length-biased pause laws, tabulated once per parameter set (a world that
    builds a new SurvivorMobility at every reset pays for the tables once)."""
    return flight_law(p), pause_law(p), pause_law(p, weight_power=1.0)


def flight_law(p: MobilityParams, **kw: Any) -> TruncatedPowerLaw:
    """The displacement law of ``p``, in metres."""
    return TruncatedPowerLaw(p.beta, p.dr0_m, p.kappa_m, p.dr_min_m, p.dr_max_m, **kw)


def pause_law(p: MobilityParams, **kw: Any) -> TruncatedPowerLaw:
    """The pause law of ``p``, in seconds."""
    return TruncatedPowerLaw(p.pause_alpha, p.pause_t0_s, p.pause_tau_s, p.pause_min_s, p.pause_max_s, **kw)


class SurvivorMobility:
    """n survivors walking on a grid with buildings (or n in each of E areas, for a batch of worlds).

    ``blocked`` is (X, Y), or (E, X, Y) for E areas of the same size, each with its own buildings;
    ``area[i]`` tells which area survivor i walks in, and ``pos`` / ``cells`` are local to it.

    Each mobile survivor repeats a cycle: a pause (drawn, rounded stochastically to whole steps so
    the mean pause is kept), then a walk of the drawn displacement in a uniform direction, taking
    ``ceil(distance / (speed * step_s))`` whole steps at a speed just under ``speed_mps``. Cycles are
    kept as whole step numbers, so the pause and walk phases are exact (a fractional clock can let a
    walk run a step long) and the only event is the end of a cycle.

    A walker whose next cell would be blocked (a building, or the grid border) stays where it is
    for that step and bounces: its velocity is reversed on each axis whose cell boundary it was
    crossing, and it walks on for the rest of its drawn walk time. Bouncing keeps the drawn flight
    time, keeps survivors spread over the area (ending walks at the border piles survivors up on the
    edges and in the corners as soon as flights are longer than the grid, which most are on a small
    grid; clamping waypoints to the grid does the same), and cannot loop on resampling next to a
    wall. Moves are checked at substeps of at most one cell, so a walker never jumps over a
    building; it may clip a building's corner by less than a cell between two checks.

    ``pos`` (float64) and ``cells`` (intp) are (n, 2) views of internal row-major arrays, updated in
    place by :meth:`step` (so a reference to them stays current, and ``pos[:, 0]`` is contiguous).
    Random draws are made in batches ahead of use from the generator given, so a step costs a fixed
    few array operations; the same generator state gives the same trajectories. Everyone starts in
    a pause whose remaining length is drawn from the length-biased pause law (the stationary state
    of a pause), so not everyone starts walking at step 0.
    """

    def __init__(self, params: MobilityParams, n: int, blocked: np.ndarray, cell_m: float, step_s: float,
                 rng: np.random.Generator) -> None:
        blocked = np.asarray(blocked)
        if blocked.ndim not in (2, 3) or blocked.dtype != bool:
            raise ValueError(f"blocked: expected a 2-D or 3-D bool array, got {blocked.dtype} "
                             f"{blocked.shape}")
        if n < 0 or not cell_m > 0 or not step_s > 0:
            raise ValueError(f"need n >= 0, cell_m > 0, step_s > 0; got {n}, {cell_m}, {step_s}")
        areas = blocked.reshape(-1, *blocked.shape[-2:])  # (E, X, Y): n survivors in each area
        self.n_areas = len(areas)
        frees = [np.flatnonzero(~a.ravel()) for a in areas]
        if n and min(f.size for f in frees) == 0:
            raise ValueError("blocked: no free ground cell to place survivors on")
        self.params, self.rng = params, rng
        self.n = n = n * self.n_areas
        sx, sy = self._shape = areas.shape[1:]
        step_cells = params.speed_mps * step_s / cell_m  # walking distance per step, in cells
        k = max(1, int(np.ceil(step_cells)))  # substeps of at most one cell
        # the border is a wall, k cells thick so that every substep indexes inside the padded grid;
        # areas are stacked, and survivor i indexes its own area's plane through _area_off[i]
        wall = np.pad(areas, ((0, 0), (k, k), (k, k)), constant_values=True)
        self._wall = wall.ravel()
        self._sy2, self._pad = np.intp(sy + 2 * k), float(k)
        self.area = np.repeat(np.arange(self.n_areas), n // max(self.n_areas, 1))
        self._area_off = self.area * np.intp(wall[0].size)
        self._frac = (np.arange(1, k + 1) / k)[:, None]  # substeps 1..k, as fractions of a step
        self._step_cells, self._cell_m, self._step_s = step_cells, cell_m, step_s
        self._flights, self._pauses, residual_law = _laws(params)
        self._batch = max(256, 4 * n)  # draws per refill: a few hundred steps' worth
        self._draws, self._drawn = np.empty((4, 0)), 0
        self._t = 0.0  # steps done
        self._tcol = np.zeros((4, 1))

        # state, one column per survivor: x, y (cells), vx, vy (cells per step), the last step of
        # its cycle and its first walking step (step numbers; inf for the trapped)
        self._S = np.zeros((6, n))
        self._Sflat = self._S.reshape(-1)
        self._C = np.zeros((2, n), dtype=np.intp)
        self._Cflat = self._C.reshape(-1)
        per = n // self.n_areas
        cell = (np.concatenate([f[rng.integers(f.size, size=per)] for f in frees]) if n
                else np.zeros(0, dtype=np.intp))
        self._S[:2] = np.stack([cell // sy, cell % sy]) + rng.random((2, n))
        np.copyto(self._C, self._S[:2], casting="unsafe")
        self.pos, self.cells = self._S[:2].T, self._C.T
        self.trapped = rng.random(n) < params.trapped_share
        self._S[4:] = np.inf  # the trapped never walk and are never due
        self._rows6 = np.arange(6, dtype=np.intp)[:, None] * n  # survivor i, row r is at r * n + i
        self._rows5 = self._rows6[:5]
        mobile = np.flatnonzero(~self.trapped)
        if mobile.size:
            residual = residual_law.sample(rng, mobile.size) * rng.random(mobile.size)
            self._start_cycles(mobile, pause=self._round_steps(residual / step_s, rng.random(mobile.size)))

    @staticmethod
    def _round_steps(steps: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Stochastic rounding to whole steps: E[result] = steps, so mean durations are kept."""
        return np.floor(steps + u)

    def _take(self, m: int) -> np.ndarray:
        """m columns of draws: velocity per step (2), pause + walk steps and pause + 1."""
        if self._drawn + m > self._draws.shape[1]:
            size = max(self._batch, m)
            rng = self.rng
            r = self._flights.sample(rng, size) / self._cell_m
            walk = np.maximum(np.ceil(r / self._step_cells), 1.0)
            pause = self._round_steps(self._pauses.sample(rng, size) / self._step_s, rng.random(size))
            a = rng.random(size) * (2 * np.pi)
            self._draws = np.stack([np.cos(a) * (r / walk), np.sin(a) * (r / walk), pause + walk, pause + 1])
            self._drawn = 0
        i = self._drawn
        self._drawn += m
        return self._draws[:, i:i + m]

    def _start_cycles(self, idx: np.ndarray, pause: np.ndarray | None = None) -> None:
        """New cycle from now for survivors ``idx``: a pause (drawn unless given), then a new walk."""
        d = self._take(idx.size)
        if pause is not None:  # walk steps = (pause + walk) - (pause + 1) + 1
            d = np.stack([d[0], d[1], pause + d[2] - d[3] + 1, pause + 1])
        self._tcol[2:] = self._t
        self._Sflat[idx + self._rows6[2:]] = d + self._tcol

    def teleport(self, cells: np.ndarray) -> None:
        """Put the survivors at the centres of the given (n, 2) free cells (tests, scripted scenes).

        Each keeps its trapped flag and the timing of its current pause or walk; nothing is drawn.
        """
        cells = np.asarray(cells)
        if cells.shape != (self.n, 2) or (cells.size and not np.issubdtype(cells.dtype, np.integer)):
            raise ValueError(f"cells: expected ({self.n}, 2) integer cells, got {cells.dtype} {cells.shape}")
        flat = (cells[:, 0] + int(self._pad)) * self._sy2 + cells[:, 1] + int(self._pad) + self._area_off
        outside = ((cells < 0) | (cells >= np.array(self._shape))).any(axis=1)
        if outside.any() or self._wall[flat[~outside]].any():
            raise ValueError("cells: a survivor must stand on a free cell inside the grid")
        self._S[:2] = cells.T + 0.5
        self._C[:] = cells.T

    def step(self) -> None:
        """Advance one world step (``step_s`` seconds); no Python loop over survivors.

        Only the walkers (about a third of the survivors) are gathered and moved, with 1-D gathers
        and scatters on flat indices, which cost less than whole-array arithmetic on everyone. At n
        in the hundreds the cost is the overhead of its ~25 numpy calls (~0.5-1 us each), not the
        arithmetic; going much lower would take a compiled kernel.
        """
        self._t = t = self._t + 1.0
        mv = (self._S[5] <= t).nonzero()[0]
        if not mv.size:
            return
        gi = mv + self._rows5
        g = self._Sflat.take(gi)  # x, y, vx, vy, end of each walker
        c = g[2:4, None] * self._frac  # positions after substeps 1..k, (2, k, m)
        c += g[:2, None]
        c += self._pad  # floor(x) + k indexes the padded grid (truncation is floor: all positive)
        ci = c.astype(np.intp)
        flat = ci[0] * self._sy2
        flat += ci[1]
        if self.n_areas > 1:
            flat += self._area_off[mv]
        hit = self._wall.take(flat)
        if hit.any():  # stay put this step and bounce: reverse the velocity on each axis crossed
            b = hit[0] if len(hit) == 1 else hit.any(axis=0)
            flip = ci[:, -1] != (g[:2] + self._pad).astype(np.intp)
            flip &= b
            np.negative(g[2:4], out=g[2:4], where=flip)
            np.subtract(c[:, -1], self._pad, out=g[:2], where=~b)  # where not: keeps the old position
        else:
            np.subtract(c[:, -1], self._pad, out=g[:2])  # exact: a float >= k minus the integer k
        self._Sflat[gi[:4]] = g[:4]
        self._Cflat[gi[:2]] = g[:2].astype(np.intp)
        due = mv[g[4] <= t]  # a cycle ends while walking, so those due are among the walkers
        if due.size:
            self._start_cycles(due)
