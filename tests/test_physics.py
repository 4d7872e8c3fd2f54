"""Physics validation (services/physics): the controller flies, wind and GPS cost, the run is seeded, the
command refuses bad arguments, and ``dreus validate physics --quick`` runs end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.physics.config import PhysicsConfig
from services.physics.control import Cascade, Quintic, ViaQuintic
from services.physics.disturbance import dryden_low_altitude
from services.physics.quadrotor import HUMMINGBIRD, IRIS
from services.physics.seam import Layout, cube_centres, cubes_of

pytest.importorskip("mujoco")


def _layout(uavs=((1, 1, 2),), debris=(), building=None) -> Layout:
    hm = np.zeros((8, 8), dtype=int)
    sev = np.full((8, 8), 3)
    if building is not None:
        hm[building] = 4
        sev[building] = 1
    return Layout(10.0, (8, 8, 6), hm, sev, np.array(uavs), np.array(debris, dtype=int).reshape(-1, 3))


def _fly(phys: PhysicsConfig, moves, seed=0, step_s=3.0, layout=None):
    from services.physics.mujoco_sim import MujocoSim

    layout = layout or _layout()
    sim = MujocoSim(phys)
    sim.reset(layout, seed)
    cells, logs = layout.uav_cells.copy(), []
    for d in moves:
        cells = cells + np.array(d)
        sim.command(cube_centres(cells, layout.cell_m), np.zeros((len(cells), 3)))
        logs.append(sim.advance(step_s))
    return sim, cells, logs


def test_quintic_meets_its_boundary_conditions():
    rng = np.random.default_rng(0)
    p0, v0, a0, p1, v1 = (rng.normal(size=(4, 3)) for _ in range(5))
    q = Quintic(p0, v0, a0, p1, v1, 2.0)
    for got, want in zip(q.at(0.0), (p0, v0, a0), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-9)
    p, v, a = q.at(2.0 - 1e-9)
    np.testing.assert_allclose(p, p1, atol=1e-6)
    np.testing.assert_allclose(v, v1, atol=1e-6)
    np.testing.assert_allclose(a, 0.0, atol=1e-5)
    nan = np.full((4, 3), np.nan)  # no via point: the same path as the one-piece quintic
    two = ViaQuintic(p0, v0, a0, p1, v1, 2.0, nan, nan)
    for t in (0.3, 1.0, 1.7):
        np.testing.assert_allclose(two.at(t)[0], q.at(t)[0], atol=1e-9)


def test_mixer_gives_the_asked_thrust_and_torque_when_it_can_and_stays_in_range_when_not():
    ctrl = Cascade(IRIS, 2)
    want_c, want_t = np.array([15.0, 60.0]), np.array([[0.3, -0.2, 0.02], [5.0, 5.0, 1.0]])
    f = ctrl.mix(want_c, want_t)
    back = f @ IRIS.mixer().T
    np.testing.assert_allclose(back[0], [15.0, 0.3, -0.2, 0.02], atol=1e-9)  # feasible: exact
    assert (f >= 0).all() and (f <= IRIS.max_thrust + 1e-9).all()  # infeasible: clipped into range


def test_platform_is_the_cited_iris():
    d = IRIS.describe()
    assert d["mass_kg"] == pytest.approx(1.545)
    assert d["max_thrust_per_rotor_n"] == pytest.approx(5.84e-6 * 1100**2, rel=1e-3)
    assert 1.8 < d["thrust_to_weight"] < 1.9
    assert "iris.sdf" in d["source"]


def test_the_second_platform_is_the_cited_hummingbird():
    d = HUMMINGBIRD.describe()
    assert d["mass_kg"] == pytest.approx(0.716)
    assert d["max_thrust_per_rotor_n"] == pytest.approx(8.54858e-6 * 838**2, rel=1e-3)
    assert d["thrust_to_weight"] == pytest.approx(3.42, abs=0.01)
    assert d["arm_m"] == pytest.approx(0.17) and "hummingbird.xacro" in d["source"]
    thrust = Cascade(HUMMINGBIRD, 1).mix(np.array([10.0]), np.array([[0.1, 0.0, 0.0]]))[0]
    assert thrust[1] > thrust[3] and thrust[0] == pytest.approx(thrust[2])  # a roll: left rotor up, right down


def test_a_diagonal_in_two_seconds_is_flown_by_the_hummingbird_and_not_by_the_iris():
    """14.1 m from rest to rest in 2 s needs more than 14 m/s^2 sideways: the Iris (thrust-to-weight
    1.86) falls behind; the Hummingbird (3.42) with a 70 degree tilt limit arrives in time."""
    moves = [(1, 1, 0), (1, 1, 0), (-1, 1, 0)]
    _, _, fast = _fly(PhysicsConfig(), moves, step_s=2.0, layout=_layout(uavs=((1, 1, 2),)))  # the default
    _, _, slow = _fly(PhysicsConfig(platform="iris"), moves, step_s=2.0, layout=_layout(uavs=((1, 1, 2),)))
    assert all(log.arrival_s[0] <= 2.0 for log in fast)
    assert not all(log.arrival_s[0] <= 2.0 for log in slow)


def test_each_platform_is_flown_with_its_own_controller_limits_unless_told_otherwise():
    from services.physics.mujoco_sim import MujocoSim

    assert PhysicsConfig().platform == "hummingbird"  # the one that flies the small preset's 2 s step
    assert PhysicsConfig().limits() == (70.0, 15.0)
    assert PhysicsConfig(platform="iris").limits() == (55.0, 12.0)
    assert PhysicsConfig(platform="iris", tilt_max_deg=40.0, max_speed_mps=8.0).limits() == (40.0, 8.0)
    sim = MujocoSim(PhysicsConfig(platform="iris"))
    sim.reset(_layout(), 0)
    assert np.isclose(sim.ctrl.tan_tilt, np.tan(np.radians(55.0)))


def test_controller_reaches_a_waypoint_in_calm_air():
    sim, cells, logs = _fly(PhysicsConfig(), [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 0, 0)])
    pos, quat, vel = sim.poses()
    assert np.linalg.norm(pos[0] - cube_centres(cells, 10.0)[0]) < 0.3
    assert np.linalg.norm(vel[0]) < 0.5 and abs(quat[0, 0]) > 0.99  # at rest, level
    assert all(np.isfinite(log.arrival_s[0]) and log.arrival_s[0] <= 3.0 for log in logs)
    assert (cubes_of(pos, 10.0) == cells).all()
    assert sum(int(v.sum()) for log in logs for v in log.contacts.values()) == 0


def test_wind_increases_tracking_error():
    moves = [(1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0)]
    _, _, calm = _fly(PhysicsConfig(platform="iris"), moves)
    _, _, windy = _fly(PhysicsConfig(platform="iris", wind_mps=10.0), moves)
    p95 = [np.percentile(np.concatenate([log.tracking_m.ravel() for log in run]), 95) for run in (calm, windy)]
    assert p95[1] > 1.5 * p95[0]
    hover = IRIS.mass_kg * 9.81 * 3.0 * len(moves)  # calm air: weight x time, plus accelerating and braking
    assert hover < sum(log.thrust_ns[0] for log in calm) < 1.25 * hover


def test_gps_error_moves_the_true_position_off_the_target():
    moves = [(0, 0, 0)] * 4
    _, _, ideal = _fly(PhysicsConfig(), moves)
    _, _, noisy = _fly(PhysicsConfig(gps_sigma_m=3.0), moves)
    assert max(log.end_error_m[0] for log in ideal) < 0.2
    assert np.mean([log.end_error_m[0] for log in noisy]) > 1.0


def test_same_seed_same_flight_and_another_seed_another():
    phys = PhysicsConfig(wind_mps=8.0, gps_sigma_m=1.0)
    runs = [_fly(phys, [(1, 0, 0), (0, 1, 0)], seed=s)[0].poses()[0] for s in (3, 3, 4)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


def test_flying_into_a_building_is_a_continuous_collision():
    layout = _layout(uavs=((1, 1, 2),), building=(2, 1))
    _, _, logs = _fly(PhysicsConfig(), [(1, 0, 0)], layout=layout)
    assert logs[0].contacts["building"][0] >= 1


def test_debris_landing_on_a_hovering_quadrotor_is_one_collision_and_does_not_throw_it():
    """Debris is a hazard volume, as in the grid (a strike counts, the UAV flies on): a 10 m cube jumping
    onto a quadrotor's cube once launched it out of the grid's top (MuJoCo resolving a 5 m penetration)."""
    from services.physics.mujoco_sim import MujocoSim

    layout = _layout(uavs=((1, 1, 2),), debris=((4, 4, 2),))
    sim = MujocoSim(PhysicsConfig())
    sim.reset(layout, 0)
    hits = []
    for step in range(3):
        if step == 1:
            sim.set_debris(np.array([(1, 1, 2)]), 3.0)  # onto the UAV's cube at the end of this step
        sim.command(cube_centres(layout.uav_cells, 10.0), np.zeros((1, 3)))
        hits.append({k: int(v.sum()) for k, v in sim.advance(3.0).contacts.items()})
    assert [h["debris"] for h in hits] == [0, 1, 0]  # one onset: it stays inside, touching
    assert sum(h[k] for h in hits for k in ("boundary", "ground", "building")) == 0
    pos, _, _ = sim.poses()
    assert np.linalg.norm(pos[0] - cube_centres(layout.uav_cells, 10.0)[0]) < 0.3


def test_dryden_intensities_follow_mil_f_8785c():
    s_uv, s_w, l_uv, l_w = dryden_low_altitude(np.array([30.0]), 10.0)
    h = 30.0 / 0.3048
    assert s_w[0] == pytest.approx(1.0)
    assert s_uv[0] == pytest.approx(1.0 / (0.177 + 0.000823 * h) ** 0.4)
    assert l_w[0] == pytest.approx(30.0)
    assert l_uv[0] > l_w[0]


def test_a_diagonal_past_a_building_corner_bends_away_from_it():
    from services.env.config import load_scenario
    from services.env.observe import BUILDING
    from services.env.world import World
    from services.physics.validate import detour_vias

    world = World(load_scenario("tiny"))
    world.reset(0)
    free = np.argwhere(world.buildings.height_map == 0)
    x, y = next((x, y) for x, y in free if 1 <= x < 10 and 1 <= y < 10
                and (world.buildings.height_map[x:x + 2, y:y + 2] == 0).all())
    before = np.array([[x, y, 1]])
    side = world.geo.vol_index(np.array([[x + 1, y, 1]]))
    world.code[side] |= BUILDING
    via = detour_vias(world, before, np.array([[1, 1, 0]]))
    mid = (cube_centres(before, 10.0) + cube_centres(before + [1, 1, 0], 10.0)) / 2
    assert via[0, 0] < mid[0, 0] and via[0, 1] > mid[0, 1]  # towards the free side cube (x, y + 1)
    assert np.isnan(detour_vias(world, before, np.array([[1, 0, 0]]))).all()  # straight: no via


def test_two_crossing_diagonals_both_keep_right():
    from services.env.config import load_scenario
    from services.env.world import World
    from services.physics.validate import detour_vias

    world = World(load_scenario("tiny"))
    world.reset(0)
    world.code[:] &= 0  # an empty sky: no obstacle beside the moves
    before = np.array([[4, 4, 2], [5, 4, 2]])
    delta = np.array([[1, 1, 0], [-1, 1, 0]])  # an X through the edge between (4, 4) and (5, 5)
    via = detour_vias(world, before, delta)
    assert np.isfinite(via).all() and np.linalg.norm(via[0] - via[1]) > 3.0
    assert np.isnan(detour_vias(world, before[:1], delta[:1])).all()  # alone: straight


def test_validate_physics_quick_reports_beside_the_grid(tmp_path):
    from services.cli import main

    out = tmp_path / "v"
    assert main(["validate", "physics", "--quick", "--out", str(out)]) == 0  # the defaults: the Hummingbird
    r = json.loads((out / "results.json").read_text())
    f = r["flown"]
    assert r["steps"] == 8 and r["episodes"] == 1 and r["step_s"] == 2.0  # the small preset's step
    assert (r["platform"]["tilt_max_deg"], r["platform"]["max_speed_mps"]) == (70.0, 15.0)
    assert f["moves"] + f["holds"] == 8 * r["uavs"]
    assert f["moves_completed_pct"] >= 90.0  # calm air
    assert f["collisions_continuous"] <= r["mean"]["grid_collisions"] + 2
    assert {"grid_coverage_pct", "flown_coverage_pct", "grid_collisions"} <= set(r["mean"])
    for name in ("episodes.csv", "moves.csv", "tracking.png", "flight.gif"):
        assert (out / name).stat().st_size > 0
    from services.physics.report import write

    text = write(tmp_path, "# preface").read_text()  # the report's tables over the runs below tmp_path
    assert text.startswith("# preface") and "| v | AscTec Hummingbird | 2 s | 0 m/s | 0 m |" in text
    assert (tmp_path / "summary.csv").read_text().startswith("run,platform,step_s")
    assert 0 <= f["collision_uav_steps"] <= f["collisions_continuous"]  # onsets, at most all in separate steps
    assert f["losses_of_control"] == len(f["losses_of_control_at"])
    assert "losses of control" in text


def test_physics_bench_quick_writes_its_ratios(tmp_path):
    from bench.physics_bench import main

    assert main(["--quick", "--out", str(tmp_path / "physics.json")]) == 0
    r = json.loads((tmp_path / "physics.json").read_text())
    assert r["headline"]["real_time_ratio"] > 0 and r["headline"]["real_time_ratio_per_cpu_s"] > 0
    assert all(run["sim_s"] > 0 for run in r["runs"].values())
    assert (tmp_path / "physics.png").stat().st_size > 0


@pytest.mark.parametrize("args, needle", [
    (["--wind", "-1"], "wind_mps"),
    (["--gps-sigma", "100"], "gps_sigma_m"),
    (["--control-hz", "33"], "control_hz"),
    (["--checkpoint", "no/such.pt"], "checkpoint"),
    (["--episodes", "0"], "episodes"),
    (["--steps", "101"], "steps"),
    (["--scenario", "tiny"], "does not fit"),
    (["--platform", "crazyflie"], "platform"),
    (["--tilt-max-deg", "85"], "tilt_max_deg"),
    (["--tilt-max-deg", "5"], "tilt_max_deg"),
    (["--max-speed-mps", "0.5"], "max_speed_mps"),
])
def test_bad_arguments_print_one_line_and_exit_2(args, needle, tmp_path, capsys):
    from services.cli import main

    quick = [] if "--steps" in args else ["--quick"]  # --quick stands for 8 steps
    try:
        code = main(["validate", "physics", *quick, "--out", str(tmp_path), *args])
    except SystemExit as e:  # argparse's own refusals (a value not among the choices) exit from parsing
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_sync_moves_a_uav_to_its_flown_cube_even_beside_a_struck_one():
    from services.env.config import load_scenario
    from services.env.world import World
    from services.physics.validate import place, sync_cells

    world = World(load_scenario("tiny"))
    world.reset(0)
    world.place_debris(np.repeat(world.pos[:1], len(world.debris_positions), 0))  # debris strikes UAV 0
    free = next(c for c in np.argwhere(world.buildings.height_map == 0)
                if not (world.pos[:, :2] == c).all(1).any())
    actual = world.pos.copy()
    actual[1] = [free[0], free[1], 3]  # UAV 1's quadrotor ended in another free cube
    actual[2] = actual[0]  # UAV 2's ended in UAV 0's (debris) cube: stays where the grid has it
    cells = sync_cells(world, actual)
    assert (cells[1] == actual[1]).all() and (cells[2] == world.pos[2]).all()
    place(world, cells)
    assert (world.pos == cells).all()


def test_a_quadrotor_turned_over_is_one_loss_of_control_and_a_hovering_one_none():
    """A loss of control (turned past 90 degrees, or on the ground) is counted once, at its onset: in
    flight a collision can flip a quadrotor, which the simulation lets fly on and a real one would not."""
    from services.physics.mujoco_sim import MujocoSim

    layout = _layout(uavs=((1, 1, 2), (4, 4, 2)))
    sim = MujocoSim(PhysicsConfig())
    sim.reset(layout, 0)
    sim.command(cube_centres(layout.uav_cells, 10.0), np.zeros((2, 3)))
    assert sim.advance(1.0).upsets.tolist() == [0, 0]
    sim.data.qpos[3:7] = (0.0, 1.0, 0.0, 0.0)  # UAV 0 upside down
    first = sim.advance(0.1).upsets.tolist()
    assert first == [1, 0]
    assert sim.advance(0.05).upsets.tolist() == [0, 0]  # still over after 50 ms: the same loss, not a new one
