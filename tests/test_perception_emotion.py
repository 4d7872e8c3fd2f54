"""The torch port of fer's mini-Xception: same outputs as Keras and as a numpy run of the file's own graph,
right answers on real faces, scores in EMOTIONS order, and a clear ValueError for crops it cannot score.

Real images come from installed packages (scikit-image's astronaut, matplotlib's Grace Hopper), never the repo.
"""

from __future__ import annotations

import dataclasses
import json
import os

import cv2
import h5py
import numpy as np
import pytest
import torch

from services.common.codec import EMOTIONS
from services.perception.emotion import (
    EmotionClassifier,
    EmotionConfig,
    MiniXception,
    crop_face,
    default_weights_path,
    load_weights,
)

#: The class order of the HDF5 file, spelled out here (not imported) so that a wrong reorder fails.
FILE_ORDER = ("angry", "disgust", "fear", "happy", "sad", "surprise", "neutral")
TOL = 1e-4


def _by_name(probs_file: np.ndarray) -> np.ndarray:
    """File-order columns -> EMOTIONS-order columns, by label name."""
    return np.stack([probs_file[:, FILE_ORDER.index(name)] for name in EMOTIONS], axis=1)


@pytest.fixture(scope="module")
def clf() -> EmotionClassifier:
    return EmotionClassifier(EmotionConfig(threads=2, batch=32))


def _largest_face(bgr: np.ndarray) -> np.ndarray:
    cascade = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml")
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    boxes = cascade.detectMultiScale(grey, scaleFactor=1.1, minNeighbors=5, minSize=(50, 50))
    assert len(boxes), "the Haar cascade found no face"
    return crop_face(bgr, max(boxes, key=lambda b: int(b[2]) * int(b[3])))


@pytest.fixture(scope="module")
def faces() -> dict[str, np.ndarray]:
    """Fer-style grey crops of the two sample faces (Haar cascade, largest face)."""
    from matplotlib import cbook
    from skimage import data

    astronaut = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    with cbook.get_sample_data("grace_hopper.jpg") as f:
        hopper = cv2.imdecode(np.frombuffer(f.read(), np.uint8), cv2.IMREAD_COLOR)
    return {"astronaut": _largest_face(astronaut), "grace_hopper": _largest_face(hopper)}


@pytest.fixture(scope="module")
def inputs(clf: EmotionClassifier, faces: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 64, 64, 1) network inputs: the two real crops and four seeded random ones."""
    rng = np.random.default_rng(7)
    real = clf.preprocess(list(faces.values())).numpy()
    noise = rng.uniform(-1.0, 1.0, (4, 1, 64, 64)).astype(np.float32)
    return np.concatenate([real, noise]).transpose(0, 2, 3, 1).copy()


def _torch_probs(clf: EmotionClassifier, x_nhwc: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        raw = clf.model(torch.from_numpy(x_nhwc).permute(0, 3, 1, 2)).numpy()
    return _by_name(raw)


# ---------------------------------------------------------------- 1. the port matches the references


@pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")  # inside keras 3.16
def test_matches_keras(clf: EmotionClassifier, inputs: np.ndarray) -> None:
    os.environ.setdefault("KERAS_BACKEND", "torch")
    keras = pytest.importorskip("keras", reason="keras 3 not installed (pip install keras==3.16.0): no Keras check")
    model = keras.models.load_model(str(default_weights_path()), compile=False)
    ref = _by_name(np.asarray(model.predict(inputs, verbose=0)))
    assert np.abs(_torch_probs(clf, inputs) - ref).max() < TOL


def _np_forward(path: str, x: np.ndarray) -> np.ndarray:
    """Run the file's own graph (model_config) in numpy, NHWC, with TensorFlow's padding rules: no torch,
    and no hand-made name mapping, so it checks the port's architecture and its weight layouts."""

    def pad(x: np.ndarray, k: int, s: int, mode: str, value: float = 0.0) -> np.ndarray:
        if mode == "valid":
            return x
        pads = [(0, 0)]
        for n in x.shape[1:3]:
            total = max((-(-n // s) - 1) * s + k - n, 0)
            pads.append((total // 2, total - total // 2))
        return np.pad(x, [*pads, (0, 0)], constant_values=value)

    def windows(x: np.ndarray, k: int, s: int) -> np.ndarray:  # (N, Ho, Wo, C, k, k)
        return np.lib.stride_tricks.sliding_window_view(x, (k, k), axis=(1, 2))[:, ::s, ::s]

    def conv(x: np.ndarray, kernel: np.ndarray, s: int, mode: str) -> np.ndarray:
        kh, _, c, o = kernel.shape
        w = windows(pad(x, kh, s, mode), kh, s)
        return w.reshape(*w.shape[:3], c * kh * kh) @ kernel.transpose(2, 0, 1, 3).reshape(c * kh * kh, o)

    with h5py.File(path, "r") as f:
        layers = json.loads(f.attrs["model_config"])["config"]["layers"]
        group = f["model_weights"]
        acts: dict[str, np.ndarray] = {}
        for layer in layers:
            kind, cfg = layer["class_name"], layer["config"]
            w = {n.decode().rsplit("/", 1)[-1].split(":")[0]: group[cfg["name"]][n.decode()][()]
                 for n in group[cfg["name"]].attrs["weight_names"]} if cfg["name"] in group else {}
            ins = [acts[node[0]] for node in layer["inbound_nodes"][0]] if layer["inbound_nodes"] else [x]
            a = ins[0].astype(np.float64)
            if kind == "InputLayer":
                out = a
            elif kind == "Conv2D":
                out = conv(a, w["kernel"], cfg["strides"][0], cfg["padding"]) + w.get("bias", 0.0)
            elif kind == "SeparableConv2D":
                dk = w["depthwise_kernel"][:, :, :, 0]
                win = windows(pad(a, dk.shape[0], 1, cfg["padding"]), dk.shape[0], 1)
                out = np.einsum("nhwcij,ijc->nhwc", win, dk) @ w["pointwise_kernel"][0, 0]
            elif kind == "BatchNormalization":
                out = (a - w["moving_mean"]) / np.sqrt(w["moving_variance"] + cfg["epsilon"]) * w["gamma"] + w["beta"]
            elif kind == "Activation" and cfg["activation"] == "relu":
                out = np.maximum(a, 0.0)
            elif kind == "Activation" and cfg["activation"] == "softmax":
                e = np.exp(a - a.max(axis=1, keepdims=True))
                out = e / e.sum(axis=1, keepdims=True)
            elif kind == "MaxPooling2D":
                k, s = cfg["pool_size"][0], cfg["strides"][0]
                out = windows(pad(a, k, s, cfg["padding"], -np.inf), k, s).max(axis=(4, 5))
            elif kind == "Add":
                out = sum(i.astype(np.float64) for i in ins)
            elif kind == "GlobalAveragePooling2D":
                out = a.mean(axis=(1, 2))
            else:
                raise AssertionError(f"layer kind {kind} not in the numpy reference")
            acts[cfg["name"]] = out
    return acts[layers[-1]["config"]["name"]]


def test_matches_numpy_reference(clf: EmotionClassifier, inputs: np.ndarray) -> None:
    ref = _by_name(_np_forward(str(default_weights_path()), inputs))
    assert np.abs(_torch_probs(clf, inputs) - ref).max() < TOL


# ---------------------------------------------------------------- 2. real faces


def test_real_faces(clf: EmotionClassifier, faces: dict[str, np.ndarray]) -> None:
    probs = clf.predict([faces["astronaut"], faces["grace_hopper"]])
    assert EMOTIONS[int(probs[0].argmax())] == "happy" and probs[0].max() > 0.9
    assert EMOTIONS[int(probs[1].argmax())] == "neutral" and probs[1].max() > 0.8


# ---------------------------------------------------------------- 3. probabilities in EMOTIONS order


def test_scores_are_probabilities_in_emotions_order(clf: EmotionClassifier, faces: dict[str, np.ndarray]) -> None:
    rng = np.random.default_rng(3)
    crops = [faces["grace_hopper"], faces["astronaut"], rng.integers(0, 256, (80, 70, 3), dtype=np.uint8)]
    probs = clf.predict(crops)
    assert probs.shape == (3, len(EMOTIONS)) and probs.dtype == np.float32
    assert np.all((probs >= 0) & (probs <= 1)) and np.allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    with torch.no_grad():
        raw = clf.model(clf.preprocess(crops)).numpy()
    np.testing.assert_allclose(probs, _by_name(raw), atol=1e-6)
    # Neutral is column 6 in the file but 4 in EMOTIONS: a leaked file order would fail here.
    assert EMOTIONS.index("neutral") == 4 and int(raw[0].argmax()) == FILE_ORDER.index("neutral") == 6
    assert int(probs[0].argmax()) == 4
    assert not np.allclose(probs, raw, atol=1e-3)


# ---------------------------------------------------------------- 4. batches and bad input


def test_batch_equals_one_by_one(faces: dict[str, np.ndarray]) -> None:
    rng = np.random.default_rng(11)
    crops = [faces["astronaut"], faces["grace_hopper"]] + [
        rng.integers(0, 256, (int(rng.integers(20, 200)), int(rng.integers(20, 200)), 3), dtype=np.uint8)
        for _ in range(5)
    ]
    small = EmotionClassifier(EmotionConfig(batch=3))  # 7 faces: chunks of 3, 3, 1
    together = small.predict(crops)
    alone = np.concatenate([small.predict([c]) for c in crops])
    np.testing.assert_allclose(together, alone, atol=1e-6)


def test_empty_batch(clf: EmotionClassifier) -> None:
    out = clf.predict([])
    assert out.shape == (0, len(EMOTIONS)) and out.dtype == np.float32
    assert clf.preprocess([]).shape == (0, 1, 64, 64)


def test_preprocess_matches_fer(clf: EmotionClassifier) -> None:
    grey = np.random.default_rng(5).integers(0, 256, (90, 70), dtype=np.uint8)
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    x = clf.preprocess([grey, bgr, grey[:, :, None]])
    assert x.shape == (3, 1, 64, 64) and x.dtype == torch.float32
    expected = (cv2.resize(grey, (64, 64)).astype(np.float32) / 255.0 - 0.5) * 2.0  # fer's detect_emotions
    for i in range(3):
        np.testing.assert_allclose(x[i, 0].numpy(), expected, atol=1e-6)
    ends = clf.preprocess([np.zeros((10, 10), np.uint8), np.full((10, 10), 255, np.uint8)])
    assert float(ends[0].max()) == -1.0 and float(ends[1].min()) == 1.0


@pytest.mark.parametrize(
    ("face", "reason"),
    [
        (np.zeros((0, 10), np.uint8), "empty"),
        (np.zeros((10, 10, 3, 1), np.uint8), "shape"),
        (np.zeros(10, np.uint8), "shape"),
        (np.zeros((10, 10, 4), np.uint8), "4 channels"),
        (np.zeros((10, 10), np.float32), "dtype float32"),
        (np.zeros((10, 10, 3), np.int16), "dtype int16"),
        ([[0, 1], [2, 3]], "numpy array"),
    ],
)
def test_bad_input_raises(clf: EmotionClassifier, face: object, reason: str) -> None:
    good = np.zeros((20, 20), np.uint8)
    with pytest.raises(ValueError, match=reason) as err:
        clf.predict([good, face])  # type: ignore[list-item]
    assert "face 1" in str(err.value)


def test_crop_face_like_fer() -> None:
    img = np.full((100, 120, 3), 50, np.uint8)
    assert crop_face(img, (30, 20, 40, 30)).shape == (60, 60)  # squared to 40, +10 px each side
    assert crop_face(img, (0, 0, 40, 40)).shape == (60, 60)  # the margin comes from the padding
    with pytest.raises(ValueError, match="empty face box"):
        crop_face(img, (10, 10, 0, 5))


def test_config_and_weights(tmp_path) -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        EmotionConfig().batch = 4  # type: ignore[misc]
    with pytest.raises(ValueError, match=">= 1"):
        EmotionConfig(threads=0)
    model = load_weights()
    assert isinstance(model, MiniXception) and not model.training
    assert all(m.eps == pytest.approx(1e-3) for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    bad = tmp_path / "other.hdf5"
    with h5py.File(bad, "w") as f:
        f.attrs["model_config"] = json.dumps({"config": {"layers": []}})
        f.create_group("model_weights")
    with pytest.raises(ValueError, match="missing"):
        load_weights(bad)
