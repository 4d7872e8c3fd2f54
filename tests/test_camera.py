"""Behaviour of the camera renderer: geometry, determinism, truth, occlusion, and the real perception models."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from conftest import empty_world, make_world

from services.common.view import GroundView
from services.env.camera import Camera, CameraConfig, appearance
from services.env.config import load_scenario
from services.env.layout import Buildings
from services.env.sprites import SPRITE_TABLE, load_sprites, package_dir
from services.env.world import World


def place(world: World, xy) -> None:
    """Put world 0's survivors at continuous positions (cells), keeping their integer cells consistent."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    world.place_survivors(np.floor(xy).astype(np.intp))
    world.mobility.pos[:] = xy


def scene(z: int = 1, xy=((5.5, 5.3),), debris: int = 0, **overrides) -> World:
    """A tiny empty world (12x12x4): one UAV over cell (5, 5) at altitude z, survivors at ``xy``."""
    w = empty_world(survivors=len(xy), debris=debris, **overrides)
    w.place_uavs(np.array([[5, 5, z]]))
    if debris:
        w.place_debris(np.array([[0, 0, 1]] * debris))
    place(w, xy)
    return w


def camera(world: World, seed: int = 0, **cfg) -> Camera:
    return Camera(CameraConfig(**cfg), world.cfg, seed)


# ---------------------------------------------------------------------- geometry
def test_ground_view_round_trip_and_orientation():
    gv = GroundView(5.5, 7.5, 3.0, 640, 480)
    p = np.random.default_rng(0).uniform(-5, 15, (50, 2))
    np.testing.assert_allclose(gv.to_ground(gv.to_pixels(p)), p, atol=1e-9)
    np.testing.assert_allclose(gv.to_pixels([[5.5, 7.5]]), [[320, 240]])  # the centre is the UAV's cell centre
    uv = gv.to_pixels([[6.5, 7.5], [5.5, 8.5]])
    assert uv[0, 0] > 320 and uv[1, 1] < 240  # x to the right, y up the frame
    assert gv.px_per_cell == pytest.approx(640 / 3)
    np.testing.assert_allclose(gv.bounds, (4.0, 7.5 - 1.125, 7.0, 7.5 + 1.125))
    np.testing.assert_allclose(gv.feet(np.array([[300.0, 100.0, 340.0, 240.0]])), [[5.5, 7.5]])


@pytest.mark.parametrize("kwargs, field", [
    ({"view_cells": 0.0}, "view_cells"), ({"cx": float("nan")}, "cx"), ({"width": 0}, "width"),
    ({"height": 2.5}, "height"), ({"cy": "1"}, "cy"),
])
def test_ground_view_rejects_bad_values(kwargs, field):
    args = {"cx": 1.0, "cy": 1.0, "view_cells": 1.0, "width": 64, "height": 64, **kwargs}
    with pytest.raises(ValueError, match=field):
        GroundView(**args)
    with pytest.raises(ValueError, match="boxes"):
        GroundView(1.0, 1.0, 1.0, 64, 64).feet(np.zeros((3, 3)))


@pytest.mark.parametrize("kwargs, field", [
    ({"width": 0}, "width"), ({"height": 100_000}, "height"), ({"person_m": -1.0}, "person_m"),
    ({"person_scale": 0.0}, "person_scale"), ({"jpeg_quality": 101}, "jpeg_quality"),
    ({"min_view_cells": float("inf")}, "min_view_cells"), ({"width": 640.0}, "width"),
])
def test_bad_camera_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        CameraConfig(**kwargs)


def test_view_is_the_footprint_centred_on_the_uav():
    w = scene(z=3)
    gv = camera(w).view(w, 0)
    assert (gv.cx, gv.cy, gv.view_cells, gv.width, gv.height) == (5.5, 5.5, 3.0, 640, 640)
    assert camera(w, min_view_cells=4.0).view(w, 0).view_cells == 4.0
    w.place_uavs(np.array([[5, 5, 1]]))
    assert camera(w).view(w, 0).view_cells == 1.0


def test_survivor_positions_are_the_continuous_positions():
    w = make_world("small", seed=3)
    for _ in range(5):
        w.step(np.zeros(w.n_agents, dtype=np.int64))
    pos = w.survivor_positions
    assert pos.dtype == np.float64 and pos.shape == (w.cfg.survivors, 2)
    np.testing.assert_array_equal(np.floor(pos).astype(np.intp), w.survivor_cells)
    pos[:] = -1  # a copy
    assert (w.survivor_positions >= 0).all()


# ---------------------------------------------------------------------- determinism and appearance
def test_same_seed_same_bytes_other_seed_other_look():
    xy = [(5.3, 5.1), (5.75, 5.2), (5.5, 5.6)]
    a, b = scene(xy=xy), scene(xy=xy)
    img_a, truth_a, _ = camera(a, seed=4).render(a, 0)
    img_b, truth_b, _ = camera(b, seed=4).render(b, 0)
    assert img_a.dtype == np.uint8 and img_a.shape == (640, 640, 3)
    np.testing.assert_array_equal(img_a, img_b)
    np.testing.assert_array_equal(truth_a.boxes, truth_b.boxes)
    cam = camera(a, seed=4)
    assert cam.encode(img_a) == cam.encode(img_b)
    img_c, _, _ = camera(a, seed=5).render(a, 0)
    assert not np.array_equal(img_a, img_c)
    ids = np.arange(200)
    s4, f4 = appearance(4, ids, len(load_sprites()))
    s5, f5 = appearance(5, ids, len(load_sprites()))
    assert (s4 != s5).mean() > 0.5 and (f4 != f5).any()
    assert len(np.unique(s4)) == len(load_sprites())  # every sprite is used
    sub, _ = appearance(4, ids[[7, 3]], len(load_sprites()))  # a survivor's look does not depend on who else is seen
    np.testing.assert_array_equal(sub, s4[[7, 3]])


def test_reset_changes_the_look_and_the_seed_comes_back():
    w = scene(xy=[(5.3, 5.1), (5.75, 5.2)])
    cam = camera(w, seed=1)
    first, _, _ = cam.render(w, 0)
    cam.reset(2)
    assert not np.array_equal(cam.render(w, 0)[0], first)
    cam.reset(1)
    np.testing.assert_array_equal(cam.render(w, 0)[0], first)


def test_a_survivor_keeps_its_sprite_as_it_moves():
    w = scene(xy=[(5.5, 5.2)])
    cam = camera(w, seed=9)
    img0, t0, gv = cam.render(w, 0)
    shift = np.array([40, -20])  # px, whole and exact in cells (1/16, 1/32 of a 640 px cell): right and up
    place(w, w.survivor_positions + shift * np.array([1, -1]) / gv.px_per_cell)
    img1, t1, _ = cam.render(w, 0)
    np.testing.assert_allclose(t1.boxes[0], t0.boxes[0] + np.tile(shift, 2), atol=1e-3)
    b = t0.boxes[0]
    cu, cv = int((b[0] + b[2]) / 2), int((b[1] + b[3]) / 2)
    core0 = img0[cv - 15:cv + 15, cu - 8:cu + 8]  # the person's middle, where the sprite is opaque
    core1 = img1[cv - 15 + shift[1]:cv + 15 + shift[1], cu - 8 + shift[0]:cu + 8 + shift[0]]
    np.testing.assert_array_equal(core0, core1)


# ---------------------------------------------------------------------- truth
def test_survivor_under_the_uav_is_in_the_truth_and_far_one_is_not():
    w = scene(xy=[(5.5, 5.2), (11.5, 11.5)])
    img, truth, gv = camera(w).render(w, 0)
    assert truth.ids.tolist() == [0]
    box = truth.boxes[0]
    assert (box >= 0).all() and box[2] <= 640 and box[3] <= 640 and box[2] > box[0] and box[3] > box[1]
    np.testing.assert_allclose(truth.ground[0], [5.5, 5.2])
    assert truth.visible[0] == pytest.approx(1.0)
    assert img[int(box[1]):int(box[3]), int(box[0]):int(box[2])].std() > 10  # something is drawn there


def test_billboards_rise_into_the_frame_from_below_but_not_from_above():
    # one-cell view of cell (5, 5): feet 0.1 cell under its bottom edge still show the upper body,
    # feet 0.1 cell past its top edge show nothing (a billboard rises towards larger y)
    sprites = load_sprites()
    seed = next(s for s in range(100) if sprites[appearance(s, np.array([0]), len(sprites))[0][0]].body == 1.0)
    w = scene(xy=[(5.5, 4.9), (5.5, 6.1)])
    _, truth, gv = camera(w, seed=seed).render(w, 0)  # survivor 0 is a full-body sprite, 230 px tall
    assert truth.ids.tolist() == [0]
    box = truth.boxes[0]
    assert box[3] == gv.height and box[1] < gv.height - 50  # clipped at the bottom, reaching well in
    assert 0.2 < truth.visible[0] < 0.9


def test_feet_of_truth_boxes_are_the_ground_positions():
    xy = [(5.2, 5.1), (5.8, 5.15), (5.45, 5.55), (4.9, 4.7), (6.1, 6.3)]
    for z in (1, 3):
        w = scene(z=z, xy=xy)
        _, truth, gv = camera(w).render(w, 0)
        b = truth.boxes  # the boxes not clipped at the bottom or the sides, which would move the feet
        inside = (b[:, 3] < gv.height) & (b[:, 0] > 0) & (b[:, 2] < gv.width)
        assert inside.sum() >= 3
        err = np.linalg.norm(gv.feet(truth.boxes[inside]) - truth.ground[inside], axis=1)
        assert err.max() < 0.3 and err.max() < 2 / gv.px_per_cell  # within a couple of px, in fact


def test_higher_up_the_same_survivor_is_drawn_smaller():
    xy = [(5.5, 5.2)]
    low, high = scene(z=1, xy=xy), scene(z=3, xy=xy)
    _, t_low, _ = camera(low).render(low, 0)
    _, t_high, _ = camera(high).render(high, 0)
    h_low, h_high = (t[0, 3] - t[0, 1] for t in (t_low.boxes, t_high.boxes))
    assert h_low == pytest.approx(3 * h_high, rel=0.05)  # 1-cell view vs 3-cell view


def test_debris_below_the_uav_hides_survivors_and_debris_above_does_not():
    w = scene(z=3, xy=[(5.5, 5.3)], debris=1)
    cam = camera(w)
    clear, t_clear, _ = cam.render(w, 0)
    assert t_clear.visible[0] == pytest.approx(1.0)
    w.place_debris(np.array([[5, 5, 1]]))  # between the camera and the survivor
    hidden, t_hidden, _ = cam.render(w, 0)
    assert t_hidden.ids.tolist() == [0] and t_hidden.visible[0] < 0.2
    b = t_hidden.boxes[0].astype(int)
    assert not np.array_equal(clear[b[1]:b[3], b[0]:b[2]], hidden[b[1]:b[3], b[0]:b[2]])
    w.place_uavs(np.array([[5, 5, 2]]))
    w.place_debris(np.array([[5, 5, 3]]))  # above the UAV: not in its picture
    _, t_above, _ = cam.render(w, 0)
    assert t_above.visible[0] == pytest.approx(1.0)


def fake_world(cfg, pos, buildings=None, debris=None, survivors=None) -> SimpleNamespace:
    """A duck-typed world: exactly what the renderer reads, and nothing else."""
    return SimpleNamespace(cfg=cfg, pos=np.asarray(pos), radius_by_z=World(cfg).radius_by_z,
                           buildings=buildings if buildings is not None else one_building(cfg, 0, size=0),
                           debris_positions=np.zeros((0, 3), int) if debris is None else np.asarray(debris),
                           survivor_positions=np.zeros((0, 2)) if survivors is None else np.asarray(survivors))


def one_building(cfg, severity: int, x: int = 5, y: int = 5, size: int = 1) -> Buildings:
    ids = np.full((cfg.size_x, cfg.size_y), -1, np.int32)
    ids[x:x + size, y:y + size] = 0
    n = 1 if size else 0
    col = lambda v: np.array([v] * n, np.int64)  # noqa: E731
    return Buildings(col(x), col(y), col(size), col(size), col(2), col(severity), ids,
                     np.where(ids >= 0, 2, 0).astype(np.int16))


def test_buildings_are_roofs_over_their_cells_darker_with_damage():
    cfg = load_scenario("tiny", buildings=1, building_max_side=1)
    pos = [[5, 5, 3]]  # a 3-cell view: cell (5, 5) is the middle third of the frame
    cam = Camera(CameraConfig(), cfg, 3)
    bare, _, _ = cam.render(fake_world(cfg, pos), 0)
    frames = [cam.render(fake_world(cfg, pos, one_building(cfg, sev)), 0)[0] for sev in (0, 1, 2)]
    roof = np.s_[230:410, 230:410]  # inside the roof, off its parapet
    outside = np.ones((640, 640), bool)
    outside[205:435, 205:435] = False
    for img in frames:
        np.testing.assert_array_equal(img[outside], bare[outside])  # the ground around is untouched
        assert np.abs(img[roof].astype(int) - bare[roof]).mean() > 10  # the roof is not the ground
    light = [img[roof].mean() for img in frames]
    assert light[0] > light[1] > light[2]  # moderate damage darker than minor, severe darkest


def test_batched_world_renders_the_agents_own_world():
    cfg = load_scenario("tiny", uavs=2, debris=2, survivors=20)
    batch = World(cfg, seed=5, n_envs=2)
    batch.reset(5)
    cam = Camera(CameraConfig(), cfg, 7)
    img, truth, gv = cam.render(batch, 3)  # agent 3 = UAV 1 of world 1
    img1, truth1, gv1 = cam.render(batch.env(1), 1)
    np.testing.assert_array_equal(img, img1)
    np.testing.assert_array_equal(truth.ids, truth1.ids)
    assert gv == gv1
    with pytest.raises(IndexError):
        cam.render(batch, 4)
    with pytest.raises(ValueError, match="grid"):
        Camera(CameraConfig(), cfg.replace(size_x=13), 7).render(batch, 0)


def test_every_frame_encodes_to_a_jpeg_of_its_size_and_warm_caches_change_no_pixel():
    """The render speed is a benchmark figure (``render_ms`` in bench/results/perception.json), not an
    assert; here: what the caches (textures per altitude, scaled sprites) hand back is what a cold
    render draws, and every UAV's frame encodes to a JPEG that decodes at the frame's size."""
    import cv2

    w = make_world("small", seed=2, survivors=300, debris=40)
    cold = Camera(CameraConfig(), w.cfg, 2)
    frames = [cold.render(w, u)[0] for u in range(w.n_agents)]
    for u, frame in enumerate(frames):
        np.testing.assert_array_equal(cold.render(w, u)[0], frame)  # warm, same pixels
        np.testing.assert_array_equal(Camera(CameraConfig(), w.cfg, 2).render(w, u)[0], frame)  # a fresh camera
        jpeg = cold.encode(frame)
        decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == frame.shape
        assert np.abs(decoded.astype(int) - frame.astype(int)).mean() < 8  # a JPEG of this frame, not another


def test_sprites_come_from_installed_packages():
    sprites = load_sprites()
    assert {s.name for s in sprites} >= {"bus-left", "bus-middle", "zidane", "ancelotti", "grace-hopper"}
    for s in sprites:
        assert s.bgr.dtype == np.uint8 and s.alpha.shape == s.bgr.shape[:2]
        x0, y0, x1, y1 = (int(v) for v in s.box)
        core = s.alpha[(y0 + y1) // 2 - 5:(y0 + y1) // 2 + 5, (x0 + x1) // 2 - 5:(x0 + x1) // 2 + 5]
        assert core.min() > 0.99 and s.alpha[0, 0] < 0.01  # opaque person, transparent corners
    assert len(sprites) <= len(SPRITE_TABLE)
    assert package_dir("no_such_package_for_dreus") is None  # a missing package's sprites are skipped, not fatal


# ---------------------------------------------------------------------- the real perception models
def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area = lambda c: (c[:, 2] - c[:, 0]) * (c[:, 3] - c[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


@pytest.fixture(scope="module")
def detector():
    from services.perception.detector import PersonDetector

    return PersonDetector()


def test_real_detector_and_face_cascade_find_the_drawn_survivors(detector):
    from services.perception.detector import decode_jpeg
    from services.perception.faces import FaceDetector

    # four survivors a frame, in two rows, at the lowest altitude (a one-cell, 64 px/m view)
    xy = [(5.25, 5.1), (5.75, 5.1), (5.25, 5.55), (5.75, 5.55)]
    frames, truths, views = [], [], []
    for seed in range(4):
        w = scene(z=1, xy=xy)
        cam = camera(w, seed=seed)
        img, truth, gv = cam.render(w, 0)
        frames.append(decode_jpeg(cam.encode(img)))  # what the chain gets off the bus
        truths.append(truth)
        views.append(gv)
    found = detector.detect_many(frames)
    faces = FaceDetector()
    seen = matched = face_sprites = faces_found = 0
    for img, truth, gv, persons in zip(frames, truths, views, found, strict=True):
        assert len(truth) == 4
        if not len(persons):
            seen += int((truth.visible >= 0.8).sum())
            continue
        overlap = iou(truth.boxes.astype(np.float64), persons.boxes.astype(np.float64))
        feet = np.linalg.norm(gv.feet(truth.boxes)[:, None] - gv.feet(persons.boxes)[None], axis=2)
        hit = (overlap >= 0.3) | (feet <= 0.5)
        ok = truth.visible >= 0.8
        seen += int(ok.sum())
        matched += int(hit[ok].any(axis=1).sum())
        found_faces = faces.in_people(img, persons.boxes, persons.keypoints)
        for k in np.flatnonzero(truth.face):
            face_sprites += 1
            j = int(np.argmax(overlap[k]))
            faces_found += bool(overlap[k, j] >= 0.3 and found_faces[j] is not None)
    assert seen >= 12 and matched >= 0.7 * seen, f"{matched}/{seen} drawn survivors detected"
    assert face_sprites >= 1 and faces_found >= 1, f"{faces_found}/{face_sprites} faces found"
