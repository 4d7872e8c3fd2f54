"""The whole perception chain on real photos, and ``dreus perceive`` end to end.

Real images only, all from installed packages (Ultralytics' bus/zidane, scikit-image's astronaut, matplotlib's
Grace Hopper), so the counts and emotions below are what the shipped models really give.
"""

from __future__ import annotations

import importlib.util
import json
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
