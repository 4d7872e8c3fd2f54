"""The whole perception chain on real photos, and ``dreus perceive`` end to end.

Real images only, all from installed packages (Ultralytics' bus/zidane, scikit-image's astronaut, matplotlib's
Grace Hopper), so the counts and emotions below are what the shipped models really give.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
from matplotlib import cbook
from skimage import data

from services.common.codec import EMOTIONS
from services.perception.chain import Chain, ChainConfig, Person, annotate
from services.perception.detector import DetectorConfig
from services.perception.encodings import ENCODED, REUSED, TOO_SMALL, EncodingRule, TrackEncodings

# found without importing ultralytics: the detector sets its offline environment before that import
ASSETS = Path(importlib.util.find_spec("ultralytics").submodule_search_locations[0]) / "assets"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def chain() -> Chain:
    return Chain()


@pytest.fixture(scope="module")
def images() -> dict[str, np.ndarray]:
    hopper = cv2.imread(str(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)))
    return {"bus": cv2.imread(str(ASSETS / "bus.jpg")), "zidane": cv2.imread(str(ASSETS / "zidane.jpg")),
            "astronaut": np.ascontiguousarray(cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)), "hopper": hopper}


def _faced(persons: list[Person]) -> list[Person]:
    return [p for p in persons if p.face is not None]


def _check_person(p: Person) -> None:
    """A faced person carries a full, normalised emotion dict and a 128-d encoding; a faceless one neither."""
    if p.face is None:
        assert p.emotion is None and p.emotion_top is None and p.encoding is None
        return
    assert p.emotion is not None and list(p.emotion) == list(EMOTIONS)
    assert sum(p.emotion.values()) == pytest.approx(1.0, abs=1e-3)
    assert p.emotion_top == max(p.emotion, key=p.emotion.__getitem__)
    assert p.encoding is not None and len(p.encoding) == 128


def test_bus_four_persons(chain: Chain, images: dict[str, np.ndarray]) -> None:
    persons = chain.run(images["bus"])
    assert len(persons) == 4
    assert all(p.track_id == 0 and p.confidence is not None for p in persons)
    assert len(_faced(persons)) == 2  # the two walkers facing the camera; the others are edge/profile
    for p in persons:
        _check_person(p)
    assert set(chain.timings_ms) == {"detect", "faces", "emotion", "encoding"}


def test_zidane_two_persons_one_face(chain: Chain, images: dict[str, np.ndarray]) -> None:
    persons = chain.run(images["zidane"])
    assert len(persons) == 2
    faced = _faced(persons)
    assert len(faced) == 1 and faced[0].emotion_top == "neutral"  # Ancelotti; Zidane's lowered head: no face
    for p in persons:
        _check_person(p)


def test_astronaut_happy(chain: Chain, images: dict[str, np.ndarray]) -> None:
    (p,) = chain.run(images["astronaut"])
    _check_person(p)
    assert p.face is not None and p.emotion_top == "happy" and p.emotion is not None and p.emotion["happy"] > 0.9


def test_hopper_photo_neutral(chain: Chain, images: dict[str, np.ndarray]) -> None:
    (p,) = chain.run_photo(images["hopper"])
    _check_person(p)
    assert p.emotion_top == "neutral"


def test_photo_fallback_reports_faces_as_persons(images: dict[str, np.ndarray]) -> None:
    """A detector too strict to see anyone: run_photo falls back to the whole-image face cascade."""
    strict = Chain(ChainConfig(encode=False, detector=DetectorConfig(conf=0.99)))
    assert strict.run(images["hopper"]) == []
    (p,) = strict.run_photo(images["hopper"])
    assert p.confidence is None and p.face is not None and p.box == [float(v) for v in p.face]
    assert p.emotion_top == "neutral" and p.encoding is None


def test_annotate_copies(chain: Chain, images: dict[str, np.ndarray]) -> None:
    before = images["bus"].copy()
    out = annotate(images["bus"], chain.run(images["bus"]))
    assert out.shape == before.shape and not np.array_equal(out, before)
    assert np.array_equal(images["bus"], before)


def _dreus(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", "perceive", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_cli_image(tmp_path: Path) -> None:
    r = _dreus(str(ASSETS / "bus.jpg"), "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert cv2.imread(str(tmp_path / "bus.annotated.jpg")) is not None
    doc = json.loads((tmp_path / "bus.json").read_text())
    assert len(doc["persons"]) == 4 and doc["timings_ms"]["detect"] > 0


def test_cli_video_tracks(tmp_path: Path) -> None:
    bus = cv2.imread(str(ASSETS / "bus.jpg"))[:, :, ::-1]  # RGB for imageio
    clip = tmp_path / "clip.gif"
    iio.imwrite(clip, [np.ascontiguousarray(np.roll(bus, 4 * k, axis=1)) for k in range(4)], duration=100, loop=0)
    r = _dreus(str(clip), "--out", str(tmp_path / "out"), "--no-encode")
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    assert any(out.glob("clip.annotated.*"))
    frames = json.loads((out / "clip.json").read_text())["frames"]
    assert [f["frame"] for f in frames] == [0, 1, 2, 3]
    ids = [{p["track_id"] for p in f["persons"]} - {0} for f in frames[1:]]  # ByteTrack confirms on frame 2
    assert len(ids[0]) >= 3 and ids[0] == ids[1] == ids[2]


@pytest.mark.parametrize("case", ["corrupt", "missing", "extension"])
def test_cli_bad_input(tmp_path: Path, case: str) -> None:
    path = tmp_path / {"corrupt": "x.jpg", "missing": "nope.jpg", "extension": "x.txt"}[case]
    if case != "missing":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 1000, dtype=np.uint8).tobytes())
    r = _dreus(str(path), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dreus: error:") and str(path) in lines[0]


# --- per-track encoding cache ---------------------------------------------------------------------------------------


def _vec(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=128).astype(np.float32)


def test_track_encodings_refresh_and_grow() -> None:
    cache = TrackEncodings(refresh=3, grow=1.3)
    key = (1, 7)
    assert cache.need(key, 50) and cache.get(key) is None  # never encoded
    cache.put(key, _vec(0), 50)
    assert not cache.need(key, 50) and not cache.need(key, 64.9)  # frames 1, 2: cached (64.9 < 1.3 * 50)
    np.testing.assert_array_equal(cache.get(key), _vec(0))
    assert cache.need(key, 40)  # frame 3: refresh is due, whatever the size
    cache.put(key, _vec(1), 40)  # the refresh's newer (smaller) view replaces the old one
    assert not cache.need(key, 51.9) and cache.need(key, 52.0)  # 1.3 x 40: a clearly larger view
    cache.put(key, _vec(2), 52.0)
    np.testing.assert_array_equal(cache.get(key), _vec(2))
    assert not cache.need(key, 52.0)


def test_track_encodings_untracked_never_cached() -> None:
    cache = TrackEncodings()
    cache.put((1, 0), _vec(0), 80)
    assert cache.need((1, 0), 80) and cache.get((1, 0)) is None and len(cache) == 0


def test_track_encodings_lru_and_forget() -> None:
    cache = TrackEncodings(max_tracks=2)
    cache.put((1, 1), _vec(1), 50)
    cache.put((1, 2), _vec(2), 50)
    assert cache.get((1, 1)) is not None  # (1, 1) is now the most recently used
    cache.put((2, 1), _vec(3), 50)
    assert len(cache) == 2 and cache.get((1, 2)) is None and cache.get((1, 1)) is not None
    assert cache.forget(1) == 1 and cache.get((1, 1)) is None and cache.get((2, 1)) is not None
    assert cache.forget(99) == 0


@pytest.mark.parametrize(("kwargs", "word"), [({"refresh": 0}, "refresh"), ({"refresh": 2.5}, "refresh"),
                                              ({"grow": 0.9}, "grow"), ({"grow": float("nan")}, "grow"),
                                              ({"max_tracks": 0}, "max_tracks")])
def test_track_encodings_validation(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        TrackEncodings(**kwargs)


def test_track_encodings_bad_calls() -> None:
    cache = TrackEncodings()
    with pytest.raises(ValueError, match="face_side_px"):
        cache.need((1, 1), float("nan"))
    with pytest.raises(ValueError, match="face_side_px"):
        cache.put((1, 1), _vec(0), -1)
    with pytest.raises(ValueError, match="128"):
        cache.put((1, 1), np.zeros(64), 50)


@pytest.mark.parametrize(("field", "value"), [("refresh", 0), ("refresh", 2.5), ("grow", 0.5), ("max_tracks", 0),
                                              ("min_px", -1.0), ("min_px", float("inf"))])
def test_encoding_rule_validation(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        EncodingRule(**{field: value})


def test_encoding_rule_measures_sqrt_w_h_and_decides() -> None:
    """The one rule both paths use: size sqrt(w * h), nothing under min_px, the cache's verdict otherwise."""
    rule = EncodingRule()
    assert (rule.min_px, rule.refresh, rule.grow, rule.max_tracks) == (24.0, 30, 1.3, 4096)
    assert ChainConfig().encoding == rule
    assert EncodingRule.side((10, 10, 46, 26)) == 24.0 and EncodingRule.side((5, 5, 3, 9)) == 0.0
    cache = rule.cache()
    assert (cache.refresh, cache.grow, cache.max_tracks) == (30, 1.3, 4096)
    # 36 x 16: max(w, h) would call it 36 px, sqrt(w * h) 24 (enough); 35 x 16 is 23.7 px, too small
    assert rule.decide((0, 0, 35, 16), (1, 5), cache) == TOO_SMALL and len(cache) == 0
    assert rule.decide((0, 0, 36, 16), (1, 5), None) == ENCODED  # a photo: no cache, every big face
    assert rule.decide((0, 0, 36, 16), (1, 5), cache) == ENCODED
    cache.put((1, 5), _vec(0), 24.0)
    assert rule.decide((0, 0, 36, 16), (1, 5), cache) == REUSED
    assert rule.decide((0, 0, 40, 40), (1, 5), cache) == ENCODED  # 40 >= 1.3 x 24: a clearly larger view
    with pytest.raises(ValueError, match="encoding"):
        ChainConfig(encoding={"min_px": 10})


class _Counting:
    """Wraps a FaceEncoder's encode: how many calls, and how many faces each."""

    def __init__(self, chain: Chain, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[int] = []
        self.puts: list[tuple[tuple, float]] = []
        encode, put = chain.encoder.encode, chain.encodings.put

        def counted(image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
            self.calls.append(len(boxes))
            return encode(image, boxes)

        def recorded(key: tuple, encoding: np.ndarray, side: float) -> None:
            self.puts.append((key, side))
            put(key, encoding, side)

        monkeypatch.setattr(chain.encoder, "encode", counted)
        monkeypatch.setattr(chain.encodings, "put", recorded)


def test_stream_encodes_each_track_once(chain: Chain, images: dict[str, np.ndarray],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    count = _Counting(chain, monkeypatch)
    uav = 101
    frames = [chain.run(images["bus"], uav_id=uav) for _ in range(8)]
    # frame 0: ByteTrack has not confirmed any track (all ids 0), so its two faces are encoded as untracked;
    # frame 1: the confirmed tracks are encoded once; frames 2..7: all from the cache
    assert count.calls == [2, 2]
    tracked = sorted(k for k, _ in count.puts if k[1])  # put() ignores untracked (id 0) keys
    assert tracked == sorted({(uav, p.track_id) for p in _faced(frames[1])})
    first = {p.track_id: p.encoding for p in _faced(frames[1])}
    assert len(first) == 2 and 0 not in first
    for persons in frames:
        assert len(persons) == 4 and len(_faced(persons)) == 2
        for p in persons:
            _check_person(p)  # every faced Person still carries its 128 floats
    for persons in frames[2:]:
        assert {p.track_id: p.encoding for p in _faced(persons)} == first
    assert "encoding" in chain.timings_ms
    # a photo (no uav_id) always encodes every face
    chain.run(images["bus"])
    assert count.calls == [2, 2, 2]
    chain.forget(uav)
    assert all(chain.encodings.get((uav, t)) is None for t in first)


def _zoom(image: np.ndarray, s: float, cx: float, cy: float) -> np.ndarray:
    m = np.float32([[s, 0, cx - s * cx], [0, s, cy - s * cy]])
    return cv2.warpAffine(image, m, (image.shape[1], image.shape[0]))


def test_larger_face_re_encodes(chain: Chain, images: dict[str, np.ndarray], monkeypatch: pytest.MonkeyPatch) -> None:
    """The camera closes in on the bus walkers (5% a frame): a tracked face is re-encoded only once it is seen
    at least 1.3x the side it was last encoded at (the refresh, 30 frames, never comes in this clip)."""
    count = _Counting(chain, monkeypatch)
    uav = 102
    scales = [1.0, 1.0, 1.0] + [1.0 + 0.05 * k for k in range(1, 11)]
    sides: dict[int, list[float]] = {}
    for s in scales:
        for p in _faced(chain.run(_zoom(images["bus"], s, 300, 550), uav_id=uav)):
            _check_person(p)
            if p.track_id:
                sides.setdefault(p.track_id, []).append(math.sqrt((p.face[2] - p.face[0]) * (p.face[3] - p.face[1])))
    tracked = [(k, side) for k, side in count.puts if k[1]]
    by_track: dict[int, list[float]] = {}
    for (_, tid), side in tracked:
        by_track.setdefault(tid, []).append(side)
    assert any(len(v) >= 2 for v in by_track.values()), by_track  # some face grew enough to be re-encoded
    for v in by_track.values():
        assert all(b >= 1.3 * a for a, b in zip(v, v[1:], strict=False))  # ...and only then
    assert len(tracked) < sum(len(v) for v in sides.values()) / 2  # most frames reused the cache


def test_small_faces_get_no_encoding(chain: Chain, images: dict[str, np.ndarray],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Faces under the rule's ``min_px`` keep their emotion but get no encoding, and dlib is not called for them."""
    count = _Counting(chain, monkeypatch)
    before = chain.encode_counts["too_small"]
    monkeypatch.setattr(chain, "cfg", dataclasses.replace(chain.cfg, encoding=EncodingRule(min_px=1000.0)))
    faced = _faced(chain.run(images["bus"]))
    assert len(faced) == 2 and count.calls == []
    assert all(p.emotion_top is not None and p.encoding is None for p in faced)
    assert chain.encode_counts["too_small"] == before + 2
