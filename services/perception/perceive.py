"""``dreus perceive PATH``: the perception chain on an image or a video, for a person to look at.

Writes an annotated copy (JPEG for an image; MP4, or GIF where this OpenCV cannot write MP4, for a
video) and a JSON of the persons found, with each stage's time in ms, so the models can be checked on
real footage without a bus, a swarm or a database. A video is one UAV stream: its frames go through one
tracker in order, so track ids persist across frames. Anything unreadable is a ConfigError (one line, exit 2)
before any model loads where possible, because loading them costs seconds.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.common.config import ConfigError, positive_int
from services.perception.detector import BACKENDS, DetectorConfig

IMAGE_EXTS = {".jpg", ".jpeg", ".png"}
VIDEO_EXTS = {".mp4", ".avi", ".gif"}
STREAM = 0  # the one UAV stream a video stands for


def add_cli(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("perceive", help="run the perception chain on an image or video: annotated copy + JSON")
    p.add_argument("path", help="an image (jpg, png) or a video (mp4, avi, gif)")
    p.add_argument("--out", default="runs/perceive", help="output folder (default runs/perceive)")
    p.add_argument("--no-encode", action="store_true", help="skip the 128-d face encodings (the slowest stage)")
    p.add_argument("--threads", type=positive_int, default=2, help="torch CPU threads")
    p.add_argument("--every", type=positive_int, default=1, help="video: process one frame in EVERY")
    p.add_argument("--backend", choices=BACKENDS, default=DetectorConfig().backend,
                   help="person detector runtime (default %(default)s; onnx exports the weights once, then caches)")
    p.set_defaults(func=cmd_perceive)


def read_image(path: Path) -> np.ndarray:
    """The image as BGR uint8; ConfigError naming the file when it is not one."""
    from services.perception.detector import decode_jpeg

    try:
        return decode_jpeg(path.read_bytes())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable image ({exc})") from None


def read_video(path: Path, every: int) -> tuple[list[np.ndarray], float]:
    """Every ``every``-th frame (BGR uint8) and the frame rate; OpenCV first, imageio for what it cannot read
    (GIFs on some builds). ConfigError when neither gives a frame."""
    frames: list[np.ndarray] = []
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # ffmpeg's own stderr lines would break "one line"
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    i = 0
    while cap.isOpened():
        ok, frame = cap.read()
        if not ok:
            break
        if i % every == 0 and frame is not None and frame.ndim == 3:
            frames.append(np.ascontiguousarray(frame[:, :, :3]))
        i += 1
    cap.release()
    if not frames:
        try:
            import imageio.v3 as iio

            for i, frame in enumerate(iio.imiter(path)):
                if i % every == 0:
                    rgb = frame if frame.ndim == 3 else np.stack([frame] * 3, axis=2)
                    frames.append(np.ascontiguousarray(rgb[:, :, 2::-1]).astype(np.uint8))
        except Exception as exc:  # imageio raises many kinds for a corrupt file; all mean the same here
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise ConfigError(f"{path}: not a readable video ({type(exc).__name__}: {first})") from None
    if not frames:
        raise ConfigError(f"{path}: no frames could be read")
    return frames, (fps if 0 < fps < 240 else 10.0) / every


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> Path:
    """MP4 ('mp4v') when this OpenCV can write one, else a GIF (imageio); returns the file written."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if writer.isOpened():
        for f in frames:
            writer.write(f)
        writer.release()
        if path.is_file() and path.stat().st_size > 0:
            return path
    import imageio.v3 as iio

    gif = path.with_suffix(".gif")
    iio.imwrite(gif, [f[:, :, ::-1] for f in frames], duration=1000 / fps, loop=0)
    return gif


def _record(persons: list[Any], timings: dict[str, float]) -> dict[str, Any]:
    return {"persons": [p.to_dict() for p in persons], "timings_ms": dict(timings)}


def cmd_perceive(args: argparse.Namespace) -> int:
    from rich.console import Console

    path = Path(args.path)
    ext = path.suffix.lower()
    if ext not in IMAGE_EXTS | VIDEO_EXTS:
        raise ConfigError(f"{path}: unknown extension {ext or '(none)'} (images: jpg, png; videos: mp4, avi, gif)")
    if not path.is_file():
        raise ConfigError(f"{path}: no such file")
    image = read_image(path) if ext in IMAGE_EXTS else None
    frames, fps = ([], 0.0) if image is not None else read_video(path, args.every)

    from services.perception.chain import Chain, ChainConfig, annotate

    console = Console()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    chain = Chain(ChainConfig(threads=args.threads, encode=not args.no_encode,
                              detector=DetectorConfig(backend=args.backend)))
    if image is not None:
        persons = chain.run_photo(image)
        cv2.imwrite(str(out / f"{path.stem}.annotated.jpg"), annotate(image, persons))
        doc: Any = {"source": str(path), **_record(persons, chain.timings_ms)}
        faces = sum(p.face is not None for p in persons)
        console.print(f"{path.name}: {len(persons)} persons, {faces} faces; "
                      + ", ".join(f"{k} {v:.0f} ms" for k, v in chain.timings_ms.items()))
        annotated = out / f"{path.stem}.annotated.jpg"
    else:
        from rich.progress import Progress

        drawn, records = [], []
        with Progress(console=console, transient=True) as progress:
            task = progress.add_task(f"perceiving {path.name}", total=len(frames))
            for i, frame in enumerate(frames):
                persons = chain.run(frame, uav_id=STREAM)
                drawn.append(annotate(frame, persons))
                records.append({"frame": i * args.every, **_record(persons, chain.timings_ms)})
                progress.advance(task)
        annotated = write_video(out / f"{path.stem}.annotated.mp4", drawn, fps)
        doc = {"source": str(path), "every": args.every, "frames": records}
        ids = {p["track_id"] for r in records for p in r["persons"] if p["track_id"]}
        console.print(f"{path.name}: {len(frames)} frames, {len(ids)} tracks")
    (out / f"{path.stem}.json").write_text(json.dumps(doc, indent=1))
    console.print(f"annotated: {annotated}  json: {out / f'{path.stem}.json'}")
    return 0
