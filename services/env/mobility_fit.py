"""Fit survivor-mobility parameters from geotagged records in the Dryad format of Wang & Taylor (2016).

The CSV (doi 10.5061/dryad.88354) has the columns ``disaster.event, user.anon, latitude,
longitude.anon, time``; longitudes are shifted per event for anonymity, so distances are only valid
between records of the same event (and the same user here). What is measured, per disaster type:

- displacements: the haversine distance between consecutive records of a user; one of at least
  ``move_threshold_m`` (default 10 m, about the accuracy of a phone's fix) is a move, and the moves
  are the flight sample, fitted on [move_threshold_m, dr_max_m];
- pauses: a stay is a run of consecutive records that are each within ``move_threshold_m`` of the
  one before; its duration (first to last record) is a pause when a move ends it. A stay that no
  move ends is censored (we do not see when the user left) and is dropped. Stays measured from
  sparse geotags are lower bounds of the true pauses: the choice under-estimates pauses rather
  than mixing in the time spent travelling, which the raw gaps between records would;
- trapped share: the share of users with at least two records whose every displacement is below
  ``move_threshold_m`` (users with a single record tell nothing and are left out);
- speed: not measurable from sparse geotags (the time between two records is not the time spent
  walking), so the default walking speed of the type is kept.

The flight and pause laws are fitted by maximum likelihood: the negative log-likelihood of the
truncated law, with its normalising constant integrated numerically on the truncation interval,
minimised over (log beta, log offset, log cutoff) by L-BFGS-B from a few starting points.
"""

from __future__ import annotations

import csv
import hashlib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from services.common.config import ConfigError
from services.env.mobility import (
    DISASTER_TYPES,
    MobilityDataError,
    MobilityParams,
    disaster_type_of,
    load_mobility_params,
    write_mobility_params,
)

COLUMNS = ("disaster.event", "user.anon", "latitude", "longitude.anon", "time")
EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius
TIME_FORMATS = ("%a %b %d %H:%M:%S %z %Y",)  # Twitter's created_at, besides ISO-8601 and unix seconds


@dataclass(frozen=True)
class Trajectory:
    """The records of one user in one event, sorted by time (unix seconds, degrees)."""

    event: str
    disaster: str
    user: str
    row: int  # row of the user's first record in the file (1 = header)
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray


def parse_time(text: str) -> float | None:
    """Unix seconds from ISO-8601 / 'YYYY-MM-DD HH:MM:SS' (naive = UTC), unix seconds, or Twitter's
    created_at format; None when none of them fits."""
    s = text.strip()
    try:
        value = float(s)
        return value if math.isfinite(value) else None
    except ValueError:
        pass
    try:
        stamp = datetime.fromisoformat(s)
    except ValueError:
        stamp = None
        for fmt in TIME_FORMATS:
            try:
                stamp = datetime.strptime(s, fmt)
                break
            except ValueError:
                continue
        if stamp is None:
            return None
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=UTC)
    return stamp.timestamp()


def load_dryad_csv(path: str | Path) -> list[Trajectory]:
    """Read the CSV into one :class:`Trajectory` per (event, user), in order of first appearance.

    Extra columns (an R row-name column, say) are ignored. Any bad row raises
    :class:`MobilityDataError` naming the file, the row (its line in the file; the header is row 1)
    and the column: a missing value, a latitude or longitude that is not a finite number, a latitude
    outside [-90, 90], a time that does not parse, an event of no known disaster type. Longitudes
    are not range-checked: they are shifted per event.
    """
    path = Path(path)
    try:
        fh = path.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise MobilityDataError(f"{path}: cannot read ({exc.strerror})") from None
    groups: dict[tuple[str, str], list[tuple[float, float, float, int]]] = {}
    kinds: dict[str, str] = {}
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise MobilityDataError(f"{path} row 1: empty file, expected the columns {', '.join(COLUMNS)}")
        names = [h.strip().lower() for h in header]
        missing = [c for c in COLUMNS if c not in names]
        if missing:
            raise MobilityDataError(f"{path} row 1, column {missing[0]!r}: missing from the header "
                                    f"(found: {', '.join(header)})")
        ie, iu, ila, ilo, it = (names.index(c) for c in COLUMNS)
        for fields in reader:
            row = reader.line_num
            if not any(f.strip() for f in fields):
                continue  # blank line

            def value(i: int, fields: list[str] = fields, row: int = row) -> str:
                text = fields[i].strip() if i < len(fields) else ""
                if not text:
                    raise MobilityDataError(f"{path} row {row}, column {names[i]!r}: missing value")
                return text

            event, user = value(ie), value(iu)
            kind = kinds.get(event)
            if kind is None:
                kind = disaster_type_of(event)
                if kind is None:
                    raise MobilityDataError(
                        f"{path} row {row}, column 'disaster.event': unknown event {event!r} (known: the "
                        f"Wang & Taylor event names or a type keyword, see mobility.EVENT_TYPES)")
                kinds[event] = kind
            lat = _number(path, row, "latitude", value(ila))
            lon = _number(path, row, "longitude.anon", value(ilo))
            if not -90.0 <= lat <= 90.0:
                raise MobilityDataError(f"{path} row {row}, column 'latitude': {lat} is outside [-90, 90]")
            t = parse_time(value(it))
            if t is None:
                raise MobilityDataError(f"{path} row {row}, column 'time': {fields[it].strip()!r} is not a "
                                        "time (ISO-8601, 'YYYY-MM-DD HH:MM:SS' or unix seconds)")
            groups.setdefault((event, user), []).append((t, lat, lon, row))
    out = []
    for (event, user), recs in groups.items():
        recs.sort(key=lambda r: r[0])  # stable: equal times keep the file's order
        a = np.array(recs)
        out.append(Trajectory(event, kinds[event], user, int(a[:, 3].min()), a[:, 0], a[:, 1], a[:, 2]))
    return out


def _number(path: Path, row: int, column: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise MobilityDataError(f"{path} row {row}, column {column!r}: {text!r} is not a number")
    return value


def haversine_m(lat1: np.ndarray, lon1: np.ndarray, lat2: np.ndarray, lon2: np.ndarray) -> np.ndarray:
    """Great-circle distance in metres between points given in degrees."""
    p1, p2, dl = np.radians(lat1), np.radians(lat2), np.radians(np.asarray(lon2) - lon1)
    h = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


@dataclass
class TypeSamples:
    """What one disaster type's records say: flight and pause samples, user counts."""

    displacements: list[np.ndarray]
    pauses: list[float]
    users: int = 0  # with at least two records
    trapped: int = 0


def mobility_samples(trajectories: Iterable[Trajectory],
                     move_threshold_m: float = 10.0) -> dict[str, TypeSamples]:
    """Displacements, pauses and trapped users per disaster type (see the module docstring)."""
    out: dict[str, TypeSamples] = {}
    for tr in trajectories:
        s = out.setdefault(tr.disaster, TypeSamples([], []))
        if tr.t.size < 2:
            continue
        d = haversine_m(tr.lat[:-1], tr.lon[:-1], tr.lat[1:], tr.lon[1:])
        moves = d >= move_threshold_m
        s.users += 1
        s.trapped += not moves.any()
        s.displacements.append(d[moves])
        dt = np.diff(tr.t)
        stay = 0.0
        for gap, moved in zip(dt.tolist(), moves.tolist(), strict=True):
            if moved:  # a move closes the stay before it
                if stay > 0:
                    s.pauses.append(stay)
                stay = 0.0
            else:
                stay += gap
    return out


def _log_norm(beta: float, offset: float, cutoff: float, u: np.ndarray, logw: np.ndarray) -> float:
    """log of the integral of (x + offset)^-beta exp(-x / cutoff) over the grid u = log x (trapezoid)."""
    x = np.exp(u)
    g = u + logw - beta * np.log(x + offset) - x / cutoff
    top = g.max()
    return float(top + np.log(np.exp(g - top).sum()))


def fit_truncated_power_law(x: np.ndarray, lo: float, hi: float,
                            points: int = 2048) -> tuple[float, float, float]:
    """Maximum-likelihood (exponent, offset, cutoff) of (x + offset)^-exponent exp(-x / cutoff) on [lo, hi].

    Parameters are optimised in log space (all positive); the offset may run down to 1e-4 lo
    (no offset) and the cutoff up to 1e4 hi (no cutoff). Exponent, offset and cutoff trade off
    against each other when the data span few decades, so the exponent is only well determined
    when the sample covers a wide range: read the fit with that in mind.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0 or x.min() < lo or x.max() > hi or not 0 < lo < hi:
        raise ValueError(f"samples must lie in [lo, hi] with 0 < lo < hi, got [{lo}, {hi}]")
    u = np.linspace(np.log(lo), np.log(hi), points)
    w = np.full(points, u[1] - u[0])
    w[[0, -1]] /= 2
    logw = np.log(w)
    n, sum_x = x.size, x.sum()

    def nll(theta: np.ndarray) -> float:
        beta, offset, cutoff = np.exp(theta)
        log_z = _log_norm(beta, offset, cutoff, u, logw)
        return float(beta * np.log(x + offset).sum() + sum_x / cutoff + n * log_z)

    bounds = [(np.log(1e-3), np.log(10.0)), (np.log(lo * 1e-4), np.log(hi * 10)),
              (np.log(lo), np.log(hi * 1e4))]
    best = None
    med = float(np.median(x))
    for beta0, offset0, cutoff0 in ((1.5, lo, hi), (1.5, med, hi), (1.0, lo, med * 10), (2.5, med, hi * 100)):
        start = np.log([beta0, offset0, min(cutoff0, hi * 1e4)])
        res = minimize(nll, start, method="L-BFGS-B", bounds=bounds)
        if best is None or res.fun < best.fun:
            best = res
    # exp(log(10)) can come back as 10.000000000000002: clamp into the bounds the optimiser was given
    lows, highs = np.exp([b[0] for b in bounds]), np.exp([b[1] for b in bounds])
    beta, offset, cutoff = np.clip(np.exp(best.x), lows, np.minimum(highs, [10.0, np.inf, np.inf]))
    return float(beta), float(offset), float(cutoff)


def fit_mobility(data: str | Path | Iterable[Trajectory], *, move_threshold_m: float = 10.0,
                 dr_max_m: float | None = None, pause_min_s: float | None = None,
                 pause_max_s: float | None = None, min_samples: int = 30,
                 defaults: Mapping[str, MobilityParams] | None = None,
                 notes: list[str] | None = None) -> dict[str, MobilityParams]:
    """MLE mobility parameters for every disaster type present in ``data`` (a CSV path or trajectories).

    Truncation bounds left as None are the observed extremes (the MLE of a bound). A law with
    fewer than ``min_samples`` samples keeps the ``defaults`` values (the shipped file unless
    given), as do the trapped share when no user has two records, and the speed always; each such
    fallback, and the sample sizes, are appended to ``notes`` when a list is passed.
    """
    trajectories = load_dryad_csv(data) if isinstance(data, (str, Path)) else list(data)
    defaults = load_mobility_params() if defaults is None else defaults
    notes = [] if notes is None else notes
    out = {}
    for kind, s in sorted(mobility_samples(trajectories, move_threshold_m).items(),
                          key=lambda kv: DISASTER_TYPES.index(kv[0])):
        p = defaults[kind]
        fields: dict[str, float] = {}
        disp = np.concatenate(s.displacements) if s.displacements else np.empty(0)
        hi = float(disp.max()) if dr_max_m is None and disp.size else dr_max_m
        if hi is not None:
            disp = disp[disp <= hi]
        if disp.size >= min_samples and hi > move_threshold_m:
            beta, dr0, kappa = fit_truncated_power_law(disp, move_threshold_m, hi)
            fields |= dict(beta=beta, dr0_m=dr0, kappa_m=kappa, dr_min_m=move_threshold_m, dr_max_m=hi)
            what = f"{disp.size} displacements"
        else:
            what = f"{disp.size} displacements (too few: shipped flight law kept)"
        pauses = np.asarray(s.pauses, dtype=np.float64)
        lo = float(pauses.min()) if pause_min_s is None and pauses.size else pause_min_s
        top = float(pauses.max()) if pause_max_s is None and pauses.size else pause_max_s
        if lo is not None and top is not None:
            pauses = pauses[(pauses >= lo) & (pauses <= top)]
        if pauses.size >= min_samples and 0 < lo < top:
            alpha, t0, tau = fit_truncated_power_law(pauses, lo, top)
            fields |= dict(pause_alpha=alpha, pause_t0_s=t0, pause_tau_s=tau, pause_min_s=lo, pause_max_s=top)
            what += f", {pauses.size} pauses"
        else:
            what += f", {pauses.size} pauses (too few: shipped pause law kept)"
        if s.users:
            fields["trapped_share"] = s.trapped / s.users
            what += f", {s.users} users with two or more records ({s.trapped} never moved)"
        else:
            what += ", no user with two records (shipped trapped share kept)"
        try:
            out[kind] = replace(p, **fields)
        except ConfigError as exc:
            raise ConfigError(f"{kind}: the fitted parameters are not usable ({exc}); fitted on {what}") from None
        notes.append(f"{kind}: fitted on {what}")
    return out


def fit_csv_to_file(csv_path: str | Path, out_path: str | Path, **kw: object) -> dict[str, MobilityParams]:
    """Fit a Dryad CSV and write a complete parameter file (what ``dreus mobility fit CSV --out FILE``
    runs). Types absent from the data keep the shipped defaults, and the provenance says which."""
    csv_path = Path(csv_path)
    notes: list[str] = []
    defaults = load_mobility_params()
    fitted = fit_mobility(csv_path, notes=notes, defaults=defaults, **kw)
    params = {kind: fitted.get(kind, defaults[kind]) for kind in DISASTER_TYPES}
    notes += [f"{kind}: not in the data, shipped defaults" for kind in DISASTER_TYPES if kind not in fitted]
    digest = hashlib.sha256(csv_path.read_bytes()).hexdigest()[:16]
    when = datetime.now(UTC).strftime("%Y-%m-%d %H:%M")
    provenance = (
        f"Fitted by `dreus mobility fit` (services/env/mobility_fit.py) on {when} UTC from {csv_path.name} "
        f"(sha256 {digest}...), Dryad format of Wang & Taylor (2016). Maximum likelihood of the truncated "
        "power laws; displacements are haversine distances between consecutive records of a user (a move "
        "is at least the move threshold), pauses are stays ended by a move (lower bounds of true pauses). "
        "Walking speeds are the shipped defaults: speed cannot be measured from sparse geotags.\n"
        + "\n".join(notes))
    write_mobility_params(out_path, params, provenance)
    return params
