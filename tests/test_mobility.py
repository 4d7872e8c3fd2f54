"""Survivor mobility: the sampler, the walker, the parameter files and the Dryad-format fitter."""

from __future__ import annotations

import csv
import dataclasses
import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy import integrate, stats

from services.env.mobility import (
    DISASTER_TYPES,
    MobilityDataError,
    MobilityParams,
    SurvivorMobility,
    TruncatedPowerLaw,
    disaster_type_of,
    load_mobility_params,
    write_mobility_params,
)
from services.env.mobility_fit import (
    EARTH_RADIUS_M,
    fit_csv_to_file,
    fit_mobility,
    haversine_m,
    load_dryad_csv,
)

HEADER = ["disaster.event", "user.anon", "latitude", "longitude.anon", "time"]


@pytest.fixture(scope="module")
def shipped() -> dict[str, MobilityParams]:
    return load_mobility_params()


def buildings(size: int, seed: int = 0, count: int = 25) -> np.ndarray:
    rng = np.random.default_rng(seed)
    blocked = np.zeros((size, size), dtype=bool)
    for _ in range(count):
        x, y = rng.integers(0, size - 1, 2)
        w, h = rng.integers(1, 3, 2)
        blocked[x:x + w, y:y + h] = True
    return blocked


def trajectory(m: SurvivorMobility, steps: int) -> np.ndarray:
    out = np.empty((steps, m.n, 2))
    for i in range(steps):
        m.step()
        out[i] = m.pos
    return out


# ----------------------------------------------------------------------------- sampler


def test_sampler_follows_the_truncated_law() -> None:
    """KS test of the tabulated inverse-CDF sampler against the CDF integrated independently (quad
    on each interval of a fine grid), with a sample large enough to see a 1 % error in the CDF."""
    beta, dr0, kappa, lo, hi = 1.75, 150.0, 2000.0, 10.0, 5000.0
    law = TruncatedPowerLaw(beta, dr0, kappa, lo, hi)
    grid = np.geomspace(lo, hi, 3000)
    mass = [integrate.quad(lambda x: (x + dr0) ** -beta * math.exp(-x / kappa), a, b)[0]
            for a, b in zip(grid[:-1], grid[1:], strict=True)]
    ref = np.concatenate(([0.0], np.cumsum(mass)))
    ref /= ref[-1]

    def cdf(x: np.ndarray) -> np.ndarray:
        return np.interp(x, grid, ref)

    sample = law.sample(np.random.default_rng(3), 50_000)
    assert sample.min() >= lo and sample.max() <= hi
    assert stats.kstest(sample, cdf).pvalue > 0.01
    assert np.abs(law.cdf(grid) - ref).max() < 1e-3
    # the same test rejects a slightly different exponent: it can fail
    other = TruncatedPowerLaw(beta - 0.05, dr0, kappa, lo, hi).sample(np.random.default_rng(3), 50_000)
    assert stats.kstest(other, cdf).pvalue < 1e-3


# ----------------------------------------------------------------------------- walker


@pytest.mark.parametrize("kind", DISASTER_TYPES)
def test_survivors_stay_in_bounds_and_off_buildings(shipped: dict[str, MobilityParams], kind: str) -> None:
    blocked = buildings(24)
    m = SurvivorMobility(shipped[kind], 300, blocked, 10.0, 10.0, np.random.default_rng(1))
    for _ in range(400):
        m.step()
        assert m.pos.shape == (300, 2) and m.cells.shape == (300, 2)
        assert (m.pos >= 0).all() and (m.pos[:, 0] < 24).all() and (m.pos[:, 1] < 24).all()
        assert (m.cells == np.floor(m.pos)).all()
        assert not blocked[m.cells[:, 0], m.cells[:, 1]].any()


@pytest.mark.parametrize("speed", [1.2, 4.5])
def test_walkers_never_cross_a_wall(shipped: dict[str, MobilityParams], speed: float) -> None:
    """A one-cell wall across the grid splits it in two: no survivor may ever change side, even
    when a step is several cells long (substeps)."""
    blocked = np.zeros((32, 20), dtype=bool)
    blocked[16, :] = True
    params = dataclasses.replace(shipped["wildfire"], speed_mps=speed, trapped_share=0.0)
    m = SurvivorMobility(params, 400, blocked, 10.0, 10.0, np.random.default_rng(2))
    left = m.cells[:, 0] < 16
    moved = np.zeros(400, dtype=bool)
    start = m.pos.copy()
    for _ in range(300):
        m.step()
        assert ((m.cells[:, 0] < 16) == left).all()
        assert (m.cells[:, 0] != 16).all()
        moved |= (m.pos != start).any(axis=1)
    assert moved.mean() > 0.9


def test_survivors_stay_spread_out(shipped: dict[str, MobilityParams]) -> None:
    """Flights are mostly longer than a 24-cell grid: survivors must not pile up on the border (as
    they would if walks ended there) or in the corners (as clamping waypoints to the grid does)."""
    m = SurvivorMobility(shipped["earthquake"], 3000, np.zeros((24, 24), dtype=bool), 10.0, 10.0,
                         np.random.default_rng(0))
    for _ in range(600):
        m.step()
    c = m.cells
    ring = ((c == 0) | (c == 23)).any(axis=1).mean()
    corners = (((c[:, 0] <= 1) | (c[:, 0] >= 22)) & ((c[:, 1] <= 1) | (c[:, 1] >= 22))).mean()
    assert ring < 1.3 * (1 - 22 * 22 / 576)
    assert corners < 1.6 * 16 / 576


def test_trapped_never_move_and_mobile_ones_do(shipped: dict[str, MobilityParams]) -> None:
    # pauses of at most 20 min, so that every mobile survivor walks within the 300 steps (50 min)
    params = dataclasses.replace(shipped["earthquake"], trapped_share=0.4, pause_max_s=1200.0)
    m = SurvivorMobility(params, 500, buildings(24), 10.0, 10.0, np.random.default_rng(4))
    assert 0.3 < m.trapped.mean() < 0.5
    start = m.pos.copy()
    path = trajectory(m, 300)
    still = (path == start).all(axis=(0, 2))
    assert still[m.trapped].all()
    assert not still[~m.trapped].any()
    # not everyone starts walking at step 0
    first = (path[0] != start).any(axis=1)
    assert 0.0 < first[~m.trapped].mean() < 0.5


def test_same_seed_same_trajectories(shipped: dict[str, MobilityParams]) -> None:
    blocked = buildings(24)

    def run(seed: int) -> np.ndarray:
        return trajectory(SurvivorMobility(shipped["typhoon"], 100, blocked, 10.0, 10.0,
                                           np.random.default_rng(seed)), 200)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_pos_and_cells_are_live_views(shipped: dict[str, MobilityParams]) -> None:
    m = SurvivorMobility(shipped["wildfire"], 50, np.zeros((24, 24), dtype=bool), 10.0, 10.0,
                         np.random.default_rng(0))
    pos, cells = m.pos, m.cells
    assert pos.dtype == np.float64 and cells.dtype == np.intp
    trajectory(m, 50)
    assert pos is m.pos and (cells == np.floor(pos)).all()
    empty = SurvivorMobility(shipped["wildfire"], 0, np.zeros((4, 4), dtype=bool), 10.0, 10.0,
                             np.random.default_rng(0))
    empty.step()
    assert empty.pos.shape == (0, 2)


def test_walk_speed_and_pause_times_follow_the_params(shipped: dict[str, MobilityParams]) -> None:
    """On an open grid far larger than the flights: per-step displacement never exceeds the speed,
    and the share of time walking matches E[walk] / (E[walk] + E[pause]) from the laws."""
    p = dataclasses.replace(shipped["thunderstorm"], trapped_share=0.0, dr_max_m=1000.0)
    m = SurvivorMobility(p, 2000, np.zeros((2000, 2000), dtype=bool), 10.0, 10.0, np.random.default_rng(5))
    steps = 400
    prev = m.pos.copy()
    walking = 0.0
    for _ in range(steps):
        m.step()
        d = np.hypot(*(m.pos - prev).T)
        assert d.max() <= p.speed_mps * 10.0 / 10.0 + 1e-9
        walking += (d > 0).mean()
        prev = m.pos.copy()
    rng = np.random.default_rng(0)
    flights = TruncatedPowerLaw(p.beta, p.dr0_m, p.kappa_m, p.dr_min_m, p.dr_max_m).sample(rng, 200_000)
    pauses = TruncatedPowerLaw(p.pause_alpha, p.pause_t0_s, p.pause_tau_s, p.pause_min_s,
                               p.pause_max_s).sample(rng, 200_000)
    walk_steps = np.maximum(np.ceil(flights / (p.speed_mps * 10.0)), 1).mean()
    expected = walk_steps / (walk_steps + pauses.mean() / 10.0)
    assert walking / steps == pytest.approx(expected, rel=0.1)


# ----------------------------------------------------------------------------- parameter files


def test_shipped_params_have_all_types(shipped: dict[str, MobilityParams]) -> None:
    assert tuple(shipped) == DISASTER_TYPES
    assert load_mobility_params("") == shipped
    for p in shipped.values():
        assert 0 < p.dr_min_m < p.dr_max_m and 0 <= p.trapped_share <= 1 and 1.0 <= p.speed_mps <= 1.4
    assert shipped["earthquake"].trapped_share == max(p.trapped_share for p in shipped.values())


def _shipped_yaml() -> dict:
    return yaml.safe_load(Path(__file__).resolve().parents[1].joinpath(
        "services/env/mobility_params.yaml").read_text())


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["earthquake"].update(beta="abc"), "earthquake.beta: expected a number"),
    (lambda d: d["typhoon"].pop("kappa_m"), "typhoon.kappa_m: missing"),
    (lambda d: d["wildfire"].update(trapped_share=1.5), "wildfire.trapped_share"),
    (lambda d: d["winter_storm"].update(dr_max_m=5.0), "winter_storm.dr_max_m: must exceed dr_min_m"),
    (lambda d: d["thunderstorm"].update(speed=1.0), "thunderstorm.speed: unknown field"),
    (lambda d: d.pop("wildfire"), "wildfire: missing section"),
    (lambda d: d.pop("provenance"), "provenance: missing"),
])
def test_bad_params_file_names_type_and_field(tmp_path: Path, edit, message: str) -> None:
    data = _shipped_yaml()
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        load_mobility_params(path)


def test_write_then_load_round_trips(tmp_path: Path, shipped: dict[str, MobilityParams]) -> None:
    changed = dict(shipped, typhoon=dataclasses.replace(shipped["typhoon"], beta=1.234567891234))
    write_mobility_params(tmp_path / "p.yaml", changed, "test values\nsecond line")
    assert load_mobility_params(tmp_path / "p.yaml") == changed
    assert "second line" in yaml.safe_load((tmp_path / "p.yaml").read_text())["provenance"]


def test_event_names_map_to_types() -> None:
    assert disaster_type_of("Typhoon Wipha") == "typhoon"
    assert disaster_type_of("NAPA") == "earthquake"
    assert disaster_type_of("australia2") == "wildfire"
    assert disaster_type_of("Winter_Storm_Atlanta") == "winter_storm"
    assert disaster_type_of("baltimore") == "thunderstorm"
    assert disaster_type_of("picnic") is None


# ----------------------------------------------------------------------------- Dryad CSV and fitter


def destination(lat: float, lon: float, bearing: float, dist_m: float) -> tuple[float, float]:
    """The point at great-circle distance ``dist_m`` and ``bearing`` from (lat, lon), in degrees."""
    p1, l1, d = math.radians(lat), math.radians(lon), dist_m / EARTH_RADIUS_M
    p2 = math.asin(math.sin(p1) * math.cos(d) + math.cos(p1) * math.sin(d) * math.cos(bearing))
    l2 = l1 + math.atan2(math.sin(bearing) * math.sin(d) * math.cos(p1),
                         math.cos(d) - math.sin(p1) * math.sin(p2))
    return math.degrees(p2), math.degrees(l2)


TRUE = dict(beta=1.75, dr0_m=50.0, kappa_m=20_000.0, dr_min_m=10.0, dr_max_m=100_000.0,
            pause_alpha=1.8, pause_t0_s=60.0, pause_tau_s=1800.0, pause_min_s=10.0, pause_max_s=7200.0)


def write_synthetic_csv(path: Path, mobile: int = 300, legs: int = 16, trapped: int = 60,
                        seed: int = 11) -> None:
    """Users of two typhoon events in the Dryad format: mobile users alternate a stay (two records,
    one at arrival and one at departure, ``pause`` apart) and a move of a drawn displacement;
    trapped users post a few times from (nearly) one spot. One event's longitudes are shifted
    beyond 180 degrees, as the anonymisation does; times are ISO or unix seconds."""
    rng = np.random.default_rng(seed)
    flights = TruncatedPowerLaw(TRUE["beta"], TRUE["dr0_m"], TRUE["kappa_m"], TRUE["dr_min_m"],
                                TRUE["dr_max_m"])
    pauses = TruncatedPowerLaw(TRUE["pause_alpha"], TRUE["pause_t0_s"], TRUE["pause_tau_s"],
                               TRUE["pause_min_s"], TRUE["pause_max_s"])
    t_base = datetime(2013, 10, 15, tzinfo=UTC).timestamp()
    rows = []
    for u in range(mobile + trapped):
        event, shift = ("Typhoon Wipha", 0.0) if u % 2 else ("halong", 250.0)
        lat, lon, t = 35.0 + rng.normal(0, 0.05), 139.0 + rng.normal(0, 0.05), t_base + rng.uniform(0, 3600)
        if u % 3:
            def fmt(s: float) -> str:
                return datetime.fromtimestamp(s, UTC).isoformat(sep=" ")
        else:
            def fmt(s: float) -> str:
                return f"{s:.3f}"
        if u >= mobile:  # trapped: jitter of a metre or two, under the 10 m threshold
            for _ in range(5):
                jl, jo = destination(lat, lon, rng.uniform(0, 2 * math.pi), rng.uniform(0, 2))
                rows.append([event, f"u{u}", jl, jo + shift, fmt(t)])
                t += rng.uniform(60, 3600)
            continue
        for d, p in zip(flights.sample(rng, legs), pauses.sample(rng, legs), strict=True):
            rows.append([event, f"u{u}", lat, lon + shift, fmt(t)])
            rows.append([event, f"u{u}", lat, lon + shift, fmt(t + p)])
            lat, lon = destination(lat, lon, rng.uniform(0, 2 * math.pi), d)
            t += p + d / 1.2
        rows.append([event, f"u{u}", lat, lon + shift, fmt(t)])
    rng.shuffle(rows)  # the loader must sort each user's records by time
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(HEADER)
        writer.writerows(rows)


def test_fitter_recovers_known_parameters(tmp_path: Path, shipped: dict[str, MobilityParams]) -> None:
    csv_path = tmp_path / "dryad.csv"
    write_synthetic_csv(csv_path)
    trajectories = load_dryad_csv(csv_path)
    assert len(trajectories) == 360 and {t.disaster for t in trajectories} == {"typhoon"}
    fitted = fit_mobility(trajectories)
    assert set(fitted) == {"typhoon"}
    f = fitted["typhoon"]
    assert f.beta == pytest.approx(TRUE["beta"], abs=0.15)
    assert f.trapped_share == pytest.approx(60 / 360, abs=0.02)
    assert f.speed_mps == shipped["typhoon"].speed_mps  # not measurable: the default is kept
    assert f.dr_min_m == 10.0 and f.dr_max_m <= TRUE["dr_max_m"]
    # the pause law: its exponent is less well determined, its mean is
    assert f.pause_alpha == pytest.approx(TRUE["pause_alpha"], abs=0.35)
    true_pauses = TruncatedPowerLaw(TRUE["pause_alpha"], TRUE["pause_t0_s"], TRUE["pause_tau_s"],
                                    TRUE["pause_min_s"], TRUE["pause_max_s"])
    fit_pauses = TruncatedPowerLaw(f.pause_alpha, f.pause_t0_s, f.pause_tau_s, f.pause_min_s, f.pause_max_s)
    rng = np.random.default_rng(0)
    assert fit_pauses.sample(rng, 100_000).mean() == pytest.approx(true_pauses.sample(rng, 100_000).mean(),
                                                                    rel=0.1)

    out = tmp_path / "fitted.yaml"
    params = fit_csv_to_file(csv_path, out)
    loaded = load_mobility_params(out)
    assert loaded == params and tuple(loaded) == DISASTER_TYPES
    assert loaded["typhoon"] == f and loaded["earthquake"] == shipped["earthquake"]
    provenance = yaml.safe_load(out.read_text())["provenance"]
    assert "dryad.csv" in provenance and "earthquake: not in the data" in provenance


def test_haversine_is_the_great_circle_distance() -> None:
    lat, lon = destination(10.0, 20.0, 1.0, 12_345.0)
    assert haversine_m(10.0, 20.0, lat, lon) == pytest.approx(12_345.0, rel=1e-9)
    # one degree of latitude
    assert haversine_m(0.0, 0.0, 1.0, 0.0) == pytest.approx(EARTH_RADIUS_M * math.pi / 180)


GOOD = ["napa", "u1", "38.3", "-122.3", "2014-08-24 10:20:44"]


@pytest.mark.parametrize(("row", "column", "text"), [
    (["napa", "u1", "abc", "-122.3", "2014-08-24 10:20:44"], "latitude", "'abc' is not a number"),
    (["napa", "u1", "95.5", "-122.3", "2014-08-24 10:20:44"], "latitude", "outside [-90, 90]"),
    (["napa", "u1", "38.3", "nan", "2014-08-24 10:20:44"], "longitude.anon", "is not a number"),
    (["napa", "u1", "38.3", "-122.3", "yesterday"], "time", "is not a time"),
    (["napa", "u1", "38.3", "-122.3"], "time", "missing value"),
    (["napa", "", "38.3", "-122.3", "2014-08-24 10:20:44"], "user.anon", "missing value"),
])
def test_malformed_csv_names_row_and_column(tmp_path: Path, row: list[str], column: str, text: str) -> None:
    path = tmp_path / "data.csv"
    path.write_text("\n".join(",".join(r) for r in [HEADER, GOOD, GOOD, row, GOOD]) + "\n")
    with pytest.raises(MobilityDataError) as err:
        load_dryad_csv(path)
    message = str(err.value)
    assert "data.csv row 4" in message and f"column {column!r}" in message and text in message


def test_unknown_event_and_missing_column_are_named(tmp_path: Path) -> None:
    path = tmp_path / "data.csv"
    path.write_text("\n".join(",".join(r) for r in [HEADER, GOOD, ["Picnic", "u2", "1", "2", "3"]]) + "\n")
    with pytest.raises(MobilityDataError,
                       match=r"data\.csv row 3, column 'disaster\.event': unknown event 'Picnic'"):
        load_dryad_csv(path)
    path.write_text("disaster.event,user.anon,latitude,time\nnapa,u1,38.3,0\n")
    with pytest.raises(MobilityDataError, match=r"row 1, column 'longitude\.anon': missing"):
        load_dryad_csv(path)



def test_teleport_puts_survivors_on_free_cells(shipped: dict[str, MobilityParams]) -> None:
    blocked = np.zeros((12, 12), dtype=bool)
    blocked[5, 5] = True
    params = dataclasses.replace(shipped["earthquake"], trapped_share=1.0)
    m = SurvivorMobility(params, 2, blocked, 10.0, 10.0, np.random.default_rng(0))
    m.teleport(np.array([[4, 4], [0, 11]]))
    m.step()
    assert m.cells.tolist() == [[4, 4], [0, 11]] and m.pos.tolist() == [[4.5, 4.5], [0.5, 11.5]]
    for bad in ([[5, 5], [0, 0]], [[12, 0], [0, 0]], [[-1, 0], [0, 0]], [[1, 1]]):
        with pytest.raises(ValueError, match="cells"):
            m.teleport(np.array(bad))


def test_the_world_never_imports_the_fitter_or_scipy() -> None:
    """The fitter (``mobility_fit``, scipy) is for ``dreus mobility fit``; a world, and the services that run
    one, must not pay its import."""
    import subprocess
    import sys

    probe = "import sys, services.env.world; print('services.env.mobility_fit' in sys.modules, 'scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.split() == ["False", "False"]


def test_a_fit_at_the_edge_of_its_bounds_stays_inside_the_valid_range():
    """Displacements piled up at the threshold drive the exponent to its bound (10): the fitter clamps
    it there instead of returning 10.000000000000002, which the parameter check would refuse."""
    from services.env.mobility import MobilityParams
    from services.env.mobility_fit import fit_truncated_power_law

    x = 10.0 + np.random.default_rng(0).random(400) * 0.05
    beta, offset, cutoff = fit_truncated_power_law(np.append(x, 5000.0), 10.0, 5000.0)
    assert 0 < beta <= 10.0 and offset >= 0 and cutoff > 0
    MobilityParams(beta=beta, dr0_m=offset, kappa_m=cutoff, dr_min_m=10.0, dr_max_m=5000.0, pause_alpha=beta,
                   pause_t0_s=offset, pause_tau_s=cutoff, pause_min_s=10.0, pause_max_s=5000.0, trapped_share=0.1,
                   speed_mps=1.2)
