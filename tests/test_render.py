"""Tests of services/env/render.py: colours at known cells, the character map, and recorded GIFs."""

from __future__ import annotations

from types import SimpleNamespace

import imageio.v3 as iio
import numpy as np
import pytest

from services.env import render as rd
from services.env.config import WorldConfig, load_scenario
from services.env.layout import Buildings

C = 10  # pixels per cell in the fake-world tests
TOP = 3 * rd.LINE_PX


def fake_world(size_x: int = 8, size_y: int = 6) -> SimpleNamespace:
    """A hand-placed world: two buildings, two UAVs, one debris cube, a found and a lost survivor."""
    cfg = WorldConfig(name="fake", size_x=size_x, size_y=size_y, size_z=4, uavs=2, survivors=2, debris=1,
                      buildings=2, max_steps=40)
    id_map = np.full((size_x, size_y), -1, dtype=np.int32)
    id_map[1:3, 1] = 0  # severe, assessed
    id_map[5, 4] = 1  # minor, not assessed
    heights = np.array([2, 1])
    height_map = np.where(id_map >= 0, heights[id_map], 0).astype(np.int16)
    buildings = Buildings(np.array([1, 5]), np.array([1, 4]), np.array([2, 1]), np.array([1, 1]), heights,
                          np.array([2, 0]), id_map, height_map)
    reward = np.full((size_x, size_y), 50.0, dtype=np.float32)
    covered = np.zeros((size_x, size_y), dtype=bool)
    covered[:4] = True  # x < 4 covered: fresh at x = 0, overdue at x = 3
    reward[0], reward[3] = 0.0, 30.0
    reward[id_map >= 0] = np.nan
    covered[id_map >= 0] = False
    return SimpleNamespace(
        cfg=cfg, t=7, pos=np.array([[4, 2, 3], [6, 1, 1]]), debris_positions=np.array([[0, 5, 2]]),
        survivor_cells=np.array([[3, 4], [7, 0]]), detected=np.array([True, False]), buildings=buildings,
        assessed=np.array([True, False]), radius_by_z=np.array([0, 0, 1, 1]),
        reward_map=lambda: reward, covered_map=lambda: covered,
        metrics=lambda: {"coverage_pct": 40.0, "survivors_found_pct": 50.0, "collisions": 3, "reward": 12.5})


def px(img: np.ndarray, x: int, y: int, fx: int | None = None, fy: int | None = None) -> tuple:
    """Pixel (fx, fy) inside cell (x, y) (default: the cell's centre), as a tuple."""
    fx, fy = C // 2 if fx is None else fx, C // 2 if fy is None else fy
    return tuple(int(v) for v in img[img.shape[0] - (y + 1) * C + fy, x * C + fx])


def cell_pixels(img: np.ndarray, x: int, y: int) -> set[tuple]:
    rows = slice(img.shape[0] - (y + 1) * C, img.shape[0] - y * C)
    return {tuple(int(v) for v in p) for p in img[rows, x * C:(x + 1) * C].reshape(-1, 3)}


def rgb(a: np.ndarray) -> tuple:
    return tuple(int(v) for v in np.rint(a))


@pytest.fixture(scope="module")
def img() -> np.ndarray:
    return rd.render_rgb(fake_world(), cell_px=C)


def test_shape_dtype_and_auto_cell_size(img):
    assert img.shape == (TOP + 6 * C, 8 * C, 3) and img.dtype == np.uint8
    assert rd.render_rgb(fake_world(), cell_px=C, header=False).shape == (6 * C, 8 * C, 3)
    auto = rd.render_rgb(fake_world(), header=False)
    assert auto.shape[1] == 8 * rd.auto_cell_px(8, 6) and 320 <= auto.shape[1] <= 768
    assert 512 <= 128 * rd.auto_cell_px(128, 128) <= 768 and 512 <= 24 * rd.auto_cell_px(24, 24) <= 768


def test_buildings_by_severity_assessed_outlined_unassessed_hatched(img):
    assert px(img, 1, 1) == rgb(rd.SEVERITY_RGB[2])  # severe, assessed: solid red
    assert px(img, 1, 1, fx=0) == rgb(rd.OUTLINE_RGB)  # its outer edge is white
    assert px(img, 1, 1, fx=C - 2) == rgb(rd.SEVERITY_RGB[2])  # no outline inside the building
    assert rgb(rd.HATCH_RGB[2]) not in cell_pixels(img, 1, 1)
    minor = cell_pixels(img, 5, 4)  # minor, not assessed: yellow with dark stripes, no outline
    assert {rgb(rd.SEVERITY_RGB[0]), rgb(rd.HATCH_RGB[0])} <= minor and rgb(rd.OUTLINE_RGB) not in minor


def test_uavs_by_altitude_and_footprint(img):
    high, low = px(img, 4, 2), px(img, 6, 1)
    assert high == rgb(rd.UAV_HIGH_RGB) and low == rgb(rd.UAV_LOW_RGB)
    assert sum(high) > sum(low)
    w = fake_world()
    w.pos = np.array([[6, 1, 3], [6, 1, 1]])  # two UAVs over one cell: the higher one is seen
    assert px(rd.render_rgb(w, cell_px=C), 6, 1) == rgb(rd.UAV_HIGH_RGB)
    edge = px(img, 3, 2, fx=0)  # left side of the z = 3 UAV's 3x3 footprint, over x = 3 ground
    inside = px(img, 3, 2, fx=3)
    assert edge != inside and edge[2] > edge[0]  # bluer than the ground it crosses


def test_survivors_debris_and_ground(img):
    fx, fy = int(0.28 * C), int(0.72 * C)
    assert px(img, 3, 4, fx, fy) == rgb(rd.FOUND_RGB)
    assert px(img, 7, 0, fx, fy) == rgb(rd.UNFOUND_RGB)
    assert px(img, 0, 5) == rgb(rd.DEBRIS_RGB)
    assert px(img, 0, 2) == rgb(rd.HEAT_STOPS[0])  # covered, value 0: the lightest
    assert px(img, 7, 3) == rgb(rd.NEVER_COVERED_RGB)
    assert sum(px(img, 3, 0)) < sum(px(img, 0, 0))  # covered long ago is darker than just covered
    assert (img[:TOP] == rd.HEADER_BG).all(axis=2).mean() > 0.5  # a header strip with some text
    assert not (img[:TOP] == rd.HEADER_BG).all()


def test_ansi_map_characters_and_orientation():
    lines = rd.render_ansi(fake_world()).splitlines()
    assert "t=7/40" in lines[0] and "coverage 40.0%" in lines[0]
    grid = lines[1:]
    assert len(grid) == 6 and all(len(row) == 8 for row in grid)

    def at(x: int, y: int) -> str:
        return grid[5 - y][x]

    assert (at(1, 1), at(2, 1), at(5, 4)) == ("3", "3", "1")
    assert (at(4, 2), at(6, 1), at(3, 4), at(7, 0), at(0, 5)) == ("^", "^", "*", "o", "#")
    assert at(0, 0) == " " and at(7, 5) == "."


def test_ansi_downsamples_wide_grids_keeping_rare_marks():
    w = fake_world(200, 30)
    w.pos = np.array([[100, 10, 2], [0, 0, 1]])
    lines = rd.render_ansi(w).splitlines()
    grid = lines[1:]  # k = 3: 67 columns, 10 rows
    assert len(grid) == 10 and all(len(row) == 67 for row in grid)
    assert grid[9 - 10 // 3][100 // 3] == "^" and "3x3 cells" in lines[0]


def test_write_gif_and_png(tmp_path):
    frames = [np.full((10, 12, 3), v, dtype=np.uint8) for v in (0, 120, 240)]
    rd.write_gif(frames, tmp_path / "a.gif", fps=5)
    assert iio.imread(tmp_path / "a.gif", index=None).shape[:3] == (3, 10, 12)
    assert iio.immeta(tmp_path / "a.gif")["loop"] == 0  # loops forever
    rd.write_png(frames[1], tmp_path / "a.png")
    assert (iio.imread(tmp_path / "a.png")[..., :3] == 120).all()
    with pytest.raises(ValueError):
        rd.write_gif([], tmp_path / "b.gif")


# ---------------------------------------------------------------- the real world


@pytest.fixture(scope="module")
def tiny():
    from services.env.world import World

    return World(load_scenario("tiny"), seed=0)


def test_real_world_frames_differ_between_steps_and_show_uavs(tiny):
    tiny.reset(3)
    first = rd.render_rgb(tiny, cell_px=C)
    tiny.step(np.zeros(tiny.n_agents, dtype=int))  # all climb (or are refused)
    second = rd.render_rgb(tiny, cell_px=C)
    assert first.shape == second.shape == (TOP + 12 * C, 12 * C, 3)
    assert (first[TOP:] != second[TOP:]).any() and (first[:TOP] != second[:TOP]).any()
    top_uav = tiny.pos[np.argmax(tiny.pos[:, 2])]
    assert px(second, top_uav[0], top_uav[1]) == rgb(rd.altitude_rgb(top_uav[2:], tiny.cfg.size_z)[0])
    lines = rd.render_ansi(tiny).splitlines()
    assert len(lines) == 13 and all(len(row) == 12 for row in lines[1:])
    assert lines[12 - top_uav[1]][top_uav[0]] == "^"


def test_record_episode_writes_gif_with_expected_frames(tiny, tmp_path):
    from services.uav.policies import make_policy

    policy = make_policy("random", tiny.cfg, seed=1)
    path = tmp_path / "ep" / "tiny.gif"
    metrics = rd.record_episode(tiny, policy, seed=5, path=path, every=3, cell_px=6)
    assert tiny.t == tiny.cfg.max_steps == 40
    assert {k: metrics[k] for k in tiny.metrics()} == tiny.metrics() and metrics["seed"] == 5
    frames = iio.imread(path, index=None)
    assert frames.shape[0] == 15  # t = 0, 3, ..., 39, and the final t = 40
    assert frames.shape[1:3] == (TOP + 12 * 6, 12 * 6)
    assert iio.imread(path.with_suffix(".png")).shape[:2] == frames.shape[1:3]
    rd.record_episode(tiny, policy, seed=5, path=tmp_path / "capped.gif", max_frames=5, cell_px=4)
    assert iio.imread(tmp_path / "capped.gif", index=None).shape[0] == 5
    last = iio.imread(tmp_path / "capped.png")  # past the cap, the final state still ends the recording
    assert np.array_equal(last[..., :3], rd.render_rgb(tiny, cell_px=4))
