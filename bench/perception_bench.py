"""Perception benchmark: frames/s of the whole chain per detector backend, and how well it finds survivors.

    python -m bench.perception_bench --out bench/results/perception.json [--quick] [--seed S]

Frames are rendered by the UAV camera (``services.env.camera``) from the real ``small`` scenario, so people,
faces and ground truth come from the same world the swarm flies in. Three parts:

1. speed: the whole chain (YOLO11n-pose detect + ByteTrack, keypoint-guided Haar faces, mini-Xception emotion,
   dlib encodings behind the per-track ``TrackEncodings`` cache), 2 CPU threads, 640 px, for each backend
   (torch, onnx) on streams of one UAV's consecutive frames: (a) ``faces``: hovering at the lowest altitude over
   survivors whose faces are in view, (b) ``no_faces``: hovering at the top altitude over survivors, who are too
   small for a face there, and (c) ``photo_bus``: Ultralytics' bus.jpg as a clip (real photo, 4 people, 2 large
   faces). A hovering UAV is a steady stream: the world steps under it (survivors walk, debris falls) and
   ByteTrack keeps its ids, which is what the encoding cache relies on; the ``faces`` stream is also run with
   the cache off (every face encoded, as for a photo) to show what the cache buys. Each stream runs 3 rounds per
   backend, the backends' order alternating, and the median round is kept: one slow spell of the machine does not
   decide which backend wins. The speed part first waits (``--quiet-wait`` s at most) for other processes to leave
   the cores alone, and each run records ``other_cores_busy`` (CPU the rest of the machine used meanwhile, from
   /proc/stat, in cores): anything near 1 on a 2-core machine means that run's numbers are the machine's, not
   the chain's.
   Beside it, the detector alone, both backends over the same rendered frames in alternating blocks
   (``detector_only``): the backends' own difference, without the rest of the chain's noise.
2. accuracy on a real episode: every UAV's frame at every step of a seeded random-policy episode (random moves
   take the UAVs through all altitudes), detections matched to the camera's truth one-to-one, greedily by IoU
   (>= 0.3). A truth person counts for recall when at least half of it is in view (``visible >= 0.5``); a
   detection of a less visible one is still a true positive, not a false one. Overall and by altitude, plus face
   recall (truth faces whose person was matched to a detection with a face) and the top-emotion distribution.
3. an altitude sweep: UAV 0 placed over each survivor at each altitude (one look each), so that every altitude
   has people in view; the episode alone rarely puts one under the narrow low-altitude views.

Writes the JSON, a PNG beside it (``perception.png``) and prints a summary table.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from bench.common import finish, machine
from services.perception.detector import BACKENDS, DetectorConfig

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "small"
THREADS = 2
IMGSZ = 640
IOU_MATCH = 0.3
VISIBLE_MIN = 0.5
TARGET_FPS = 10.0
HOLD = 15  # frames a hovering UAV stays over one survivor before moving to the next
STREAM_UAV = 0
BUSY_OK = 0.15  # cores other processes may use during a timed run before it is run again
MAX_ATTEMPTS = 4
log = Console(stderr=True, log_path=False)


# ------------------------------------------------------------------ matching (pure)
def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of xyxy boxes (N, 4) and (M, 4). Pure."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0, None), axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def match(det: np.ndarray, truth: np.ndarray, thr: float = IOU_MATCH) -> list[tuple[int, int]]:
    """One-to-one (detection, truth) pairs, greedily by IoU (highest first), only pairs with IoU >= ``thr``. Pure.

    Greedy rather than optimal (Hungarian): with people rarely overlapping in a top-down view both give the
    same pairs, and greedy is what detection benchmarks (COCO, VOC) do."""
    iou = iou_matrix(det, truth)
    pairs: list[tuple[int, int]] = []
    if iou.size == 0:
        return pairs
    order = np.argsort(-iou, axis=None, kind="stable")
    used_d, used_t = set(), set()
    for flat in order:
        d, t = divmod(int(flat), iou.shape[1])
        if iou[d, t] < thr:
            break
        if d in used_d or t in used_t:
            continue
        used_d.add(d)
        used_t.add(t)
        pairs.append((d, t))
    return pairs


class Tally:
    """Detection and face counts against the truth, for one bucket (an altitude, or everything)."""

    def __init__(self) -> None:
        self.c: Counter = Counter()
        self.emotions: Counter = Counter()

    def add(self, persons: list[Any], truth: Any) -> None:
        det = np.array([p.box for p in persons], np.float64).reshape(-1, 4)
        pairs = match(det, truth.boxes)
        counted = np.asarray(truth.visible) >= VISIBLE_MIN
        c = self.c
        c["frames"] += 1
        c["truth"] += int(counted.sum())
        c["truth_any_visibility"] += len(truth)
        c["detections"] += len(persons)
        c["true_positives"] += len(pairs)
        c["truth_found"] += sum(bool(counted[t]) for _, t in pairs)
        c["truth_faces"] += int(np.asarray(truth.face).sum())
        c["faces_found"] += sum(bool(truth.face[t]) and persons[d].face is not None for d, t in pairs)
        c["detected_faces"] += sum(p.face is not None for p in persons)
        by_det = dict(pairs)
        c["detected_faces_on_truth_face"] += sum(
            p.face is not None and d in by_det and bool(truth.face[by_det[d]]) for d, p in enumerate(persons))
        self.emotions.update(p.emotion_top for p in persons if p.emotion_top)

    def report(self) -> dict:
        c = self.c
        ratio = lambda a, b: round(c[a] / c[b], 4) if c[b] else None  # noqa: E731
        return {**{k: int(v) for k, v in sorted(c.items())},
                "precision": ratio("true_positives", "detections"), "recall": ratio("truth_found", "truth"),
                "face_recall": ratio("faces_found", "truth_faces"),
                "face_precision": ratio("detected_faces_on_truth_face", "detected_faces"),
                "emotions_top": dict(self.emotions.most_common())}


# ------------------------------------------------------------------ frames
@dataclass
class Frame:
    image: np.ndarray
    truth: Any  # CameraTruth, or None for a photo
    z: int


def renderer_version() -> dict[str, str]:
    """sha256 (first 12 hex) of the renderer's source files: the accuracy numbers belong to one version of it."""
    import hashlib

    env = ROOT / "services" / "env"
    return {name: hashlib.sha256((env / name).read_bytes()).hexdigest()[:12]
            for name in ("camera.py", "sprites.py") if (env / name).is_file()}


def _world(seed: int) -> tuple[Any, Any]:
    from services.env.camera import Camera, CameraConfig
    from services.env.config import load_scenario
    from services.env.world import World

    cfg = load_scenario(SCENARIO)
    world = World(cfg, seed=seed)
    world.reset(seed)
    return world, Camera(CameraConfig(width=IMGSZ, height=IMGSZ), cfg, seed)


def _free(world: Any, cells: np.ndarray) -> np.ndarray:
    """(N,) True where each (N, 3) cell is free air (no building, debris or UAV; inside the grid)."""
    c = world.cfg
    cells = np.asarray(cells).reshape(-1, 3)
    inside = ((cells >= [0, 0, 1]) & (cells < [c.size_x, c.size_y, c.size_z])).all(axis=1)
    hmap = np.asarray(world.buildings.height_map)  # (X, Y): a tower fills levels 1..height
    xy = np.clip(cells[:, :2], 0, [c.size_x - 1, c.size_y - 1])
    in_b = cells[:, 2] <= hmap[xy[:, 0], xy[:, 1]]
    deb = {tuple(d) for d in np.asarray(world.debris_positions).reshape(-1, 3).tolist()}
    return inside & ~in_b & np.array([tuple(v) not in deb for v in cells.tolist()], bool)


def _place(world: Any, uav: int, x: int, y: int, z: int) -> bool:
    """Put one UAV at (x, y, z); False where that cube is not free air. The other UAVs stay where they are,
    except one that debris has struck (its cube is no longer free air, which ``place_uavs`` refuses): it is moved
    to a free cube at the top altitude."""
    pos = np.asarray(world.pos).copy()
    pos[uav] = (x, y, z)
    if not _free(world, pos[uav])[0] or ((pos == pos[uav]).all(axis=1).sum() > 1):
        return False
    c = world.cfg
    top = np.array([(i, j, c.size_z - 1) for i in range(c.size_x) for j in range(c.size_y)])
    spare = [tuple(v) for v in top[_free(world, top)].tolist()]
    taken = {tuple(v) for v in pos.tolist()}
    for i in np.flatnonzero(~_free(world, pos)):
        cell = next(v for v in spare if v not in taken)
        pos[i] = cell
        taken.add(cell)
    world.place_uavs(pos)
    return True


def hover_stream(seed: int, n: int, faces: bool) -> tuple[list[Frame], dict]:
    """``n`` consecutive frames of UAV 0 hovering over survivors: at altitude 1 over ones whose face is in view
    (``faces``), else at the top altitude over any (too small for faces there). It stays ``HOLD`` world steps over
    one survivor, or until the condition no longer holds, then moves on to the next survivor."""
    from services.common.actions import HOVER

    world, cam = _world(seed)
    z = 1 if faces else world.cfg.size_z - 1
    hover = np.full(world.n_agents, HOVER, dtype=np.int8)
    frames: list[Frame] = []
    wanted = (lambda tr: bool(tr.face.any())) if faces else (lambda tr: len(tr) > 0)
    for _ in range(3):  # passes over the survivors (they walk between passes)
        for s in range(len(world.survivor_positions)):
            if len(frames) >= n:
                break
            x, y = (int(v) for v in np.floor(np.asarray(world.survivor_positions)[s]))
            if not _place(world, STREAM_UAV, x, y, z):
                continue
            image, truth, _ = cam.render(world, STREAM_UAV)
            held = 0
            while wanted(truth) and held < HOLD and len(frames) < n:
                frames.append(Frame(image, truth, z))
                held += 1
                _, _, _, truncated, _ = world.step(hover)
                if truncated.all():
                    world.reset()
                    break
                image, truth, _ = cam.render(world, STREAM_UAV)
        if len(frames) >= n:
            break
    if len(frames) < n:
        raise RuntimeError(f"only {len(frames)} of {n} {'faces' if faces else 'no_faces'} frames could be rendered")
    meta = {"source": f"camera, {SCENARIO} scenario, seed {seed}, UAV {STREAM_UAV} hovering at z={z}",
            "frames": n, "altitude": z, "hold_steps": HOLD,
            "truth_persons_per_frame": round(float(np.mean([len(f.truth) for f in frames])), 3),
            "truth_faces_per_frame": round(float(np.mean([f.truth.face.sum() for f in frames])), 3)}
    return frames, meta


def photo_stream(n: int) -> tuple[list[Frame], dict]:
    """bus.jpg ``n`` times: a real photo (1080 x 810, 4 people, 2 faces of ~50 px) as a still clip."""
    import importlib.util

    path = Path(importlib.util.find_spec("ultralytics").submodule_search_locations[0]) / "assets" / "bus.jpg"
    image = cv2.imread(str(path))
    if image is None:
        raise RuntimeError(f"cannot read {path}")
    return [Frame(image, None, 0)] * n, {"source": f"{path.name} (ultralytics assets), the same frame {n} times",
                                         "frames": n, "shape": list(image.shape)}


# ------------------------------------------------------------------ speed
def busy_cpu_s() -> float:
    """CPU seconds all processes on the machine have used since boot (user, system, irq; not idle or iowait),
    from /proc/stat; 0.0 where there is none. With ``time.process_time`` it says what *other* processes took."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return 0.0
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(v) for v in fields[:8])
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def wait_quiet(max_s: float, busy_below: float = 0.3, window_s: float = 3.0) -> dict:
    """Wait (up to ``max_s``) until other processes use under ``busy_below`` cores over ``window_s``: a
    benchmark on 2 cores that someone else is using measures them, not the chain. Returns what it saw."""
    t0 = time.perf_counter()
    others = float("nan")
    while True:
        b0, c0, w0 = busy_cpu_s(), time.process_time(), time.perf_counter()
        time.sleep(window_s)
        wall = time.perf_counter() - w0
        others = max(busy_cpu_s() - b0 - (time.process_time() - c0), 0.0) / wall
        if others < busy_below or time.perf_counter() - t0 >= max_s:
            break
    return {"waited_s": round(time.perf_counter() - t0, 1), "other_cores_busy": round(others, 3),
            "quiet": others < busy_below}


def _pct(values: list[float]) -> dict:
    a = np.asarray(values, np.float64)
    return {"p50": round(float(np.percentile(a, 50)), 2), "p99": round(float(np.percentile(a, 99)), 2),
            "mean": round(float(a.mean()), 2)}


def run_stream(chain: Any, frames: list[Frame], cached: bool = True) -> dict:
    """The chain over a stream's frames in order (one UAV, so tracking and the encoding cache work across them);
    ``cached=False`` runs each frame as a photo: untracked, every face encoded."""
    chain.forget(STREAM_UAV)
    before = dict(chain.encode_counts)
    totals, stages, faces = [], defaultdict(list), 0
    cpu0, wall0, busy0 = time.process_time(), time.perf_counter(), busy_cpu_s()
    for f in frames:
        t0 = time.perf_counter()
        persons = chain.run(f.image, uav_id=STREAM_UAV if cached else None)
        totals.append((time.perf_counter() - t0) * 1e3)
        for k, v in chain.timings_ms.items():
            stages[k].append(v)
        faces += sum(p.face is not None for p in persons)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    others = max(busy_cpu_s() - busy0 - cpu, 0.0) / wall
    chain.forget(STREAM_UAV)
    return {"frames": len(frames), "fps": round(1e3 * len(frames) / sum(totals), 2), "chain_ms": _pct(totals),
            "cpu_cores_used": round(cpu / wall, 3), "other_cores_busy": round(others, 3),
            "stages_ms": {k: _pct(v) for k, v in stages.items()},
            "faces_found_per_frame": round(faces / len(frames), 3),
            "faces_encoded": chain.encode_counts["encoded"] - before["encoded"],
            "faces_from_cache": chain.encode_counts["reused"] - before["reused"],
            "faces_too_small_to_encode": chain.encode_counts["too_small"] - before["too_small"]}


def quiet_run(chain: Any, frames: list[Frame], cached: bool, quiet_s: float) -> dict:
    """``run_stream`` when the machine is quiet: wait up to ``quiet_s`` for the other processes to stop, run, and
    run again (``MAX_ATTEMPTS`` in all) if they took more than ``BUSY_OK`` cores meanwhile, keeping the least
    disturbed attempt. This machine is shared: a test suite started by someone else halves a 2-thread chain's
    speed, and with torch's spin-waiting thread pool its p99 grows tenfold."""
    best = None
    for attempt in range(1, MAX_ATTEMPTS + 1):
        if quiet_s > 0:
            wait_quiet(quiet_s, busy_below=BUSY_OK, window_s=2.0)
        res = run_stream(chain, frames, cached)
        res["attempts"] = attempt
        if best is None or res["other_cores_busy"] < best["other_cores_busy"]:
            best = res
        if res["other_cores_busy"] <= BUSY_OK or quiet_s <= 0:
            break
    assert best is not None
    return best


def speed(chains: dict[str, Any], streams: dict[str, list[Frame]], rounds: int, quiet_s: float,
          progress: Progress) -> dict:
    """Each stream through each backend's chain ``rounds`` times, the backends' order alternating from round to
    round (ABBA...), so that drift in the machine's speed, and whatever one backend leaves behind for the next (ONNX
    Runtime's threads spin-wait a little after each run), fall on both. Per backend and stream: the round with the
    median frames/s, with every round's frames/s beside it."""
    runs = [(name, cached) for name in streams for cached in ((True, False) if name == "faces" else (True,))]
    task = progress.add_task("speed", total=sum(len(streams[n]) for n, _ in runs) * len(chains) * rounds)
    done: dict = defaultdict(list)
    order = list(chains)
    for name, cached in runs:
        key = name if cached else f"{name}_no_cache"
        for r in range(rounds):
            for backend in (order if r % 2 == 0 else order[::-1]):
                res = quiet_run(chains[backend], streams[name], cached, quiet_s)
                progress.advance(task, len(streams[name]))
                done[backend, key].append(res)
                log.log(f"{backend:5s} {key:15s} round {r + 1}: {res['fps']:6.2f} frames/s  chain p50 "
                        f"{res['chain_ms']['p50']:.0f} ms p99 {res['chain_ms']['p99']:.0f} ms  encoded "
                        f"{res['faces_encoded']}, cached {res['faces_from_cache']}  "
                        f"other processes {res['other_cores_busy']:.2f} cores (attempt {res['attempts']})")
    out: dict = {b: {} for b in chains}
    for (backend, key), results in done.items():
        ranked = sorted(results, key=lambda x: x["fps"])
        out[backend][key] = {**ranked[len(ranked) // 2], "fps_rounds": [x["fps"] for x in results]}
    return out


def detector_ab(chains: dict[str, Any], frames: list[Frame], rounds: int, quiet_s: float, progress: Progress) -> dict:
    """The detector alone (no tracking or later stages), each backend over the same frames in blocks, the order
    alternating per round: the cleanest comparison of the two backends, since in the whole chain each shares the
    cores with OpenCV's, torch's and dlib's thread pools and the difference drowns in their noise."""
    times: dict = defaultdict(list)
    others: dict = defaultdict(list)
    order = list(chains)
    task = progress.add_task("detector A/B", total=rounds * len(order) * len(frames))
    for r in range(rounds):
        for backend in (order if r % 2 == 0 else order[::-1]):
            if quiet_s > 0:
                wait_quiet(quiet_s, busy_below=BUSY_OK, window_s=2.0)
            det = chains[backend].detector
            b0, c0, w0 = busy_cpu_s(), time.process_time(), time.perf_counter()
            for f in frames:
                t0 = time.perf_counter()
                det.detect(f.image)
                times[backend].append((time.perf_counter() - t0) * 1e3)
                progress.advance(task)
            wall = time.perf_counter() - w0
            others[backend].append(max(busy_cpu_s() - b0 - (time.process_time() - c0), 0.0) / wall)
    out = {b: {"frames": len(v), "detect_ms": _pct(v), "other_cores_busy_max": round(max(others[b]), 3)}
           for b, v in times.items()}
    log.log("detector alone: " + ", ".join(f"{b} p50 {r['detect_ms']['p50']:.1f} ms p99 {r['detect_ms']['p99']:.1f}"
                                           for b, r in out.items()))
    return out


# ------------------------------------------------------------------ accuracy
def episode(chain: Any, seed: int, steps: int, progress: Progress) -> dict:
    """Every UAV's frame at every step of a seeded random-policy episode, tallied overall and by altitude."""
    from services.uav.policies import RandomPolicy

    world, cam = _world(seed)
    policy = RandomPolicy(world.cfg, seed)
    obs = world.observe()
    overall, by_z = Tally(), defaultdict(Tally)
    render_ms: list[float] = []
    task = progress.add_task("episode", total=steps * world.n_agents)
    for _ in range(steps):
        for u in range(world.n_agents):
            t0 = time.perf_counter()
            image, truth, _ = cam.render(world, u)
            render_ms.append((time.perf_counter() - t0) * 1e3)
            persons = chain.run(image, uav_id=1000 + u)  # each UAV its own stream: tracker and encoding cache
            z = int(np.asarray(world.pos)[u, 2])
            overall.add(persons, truth)
            by_z[z].add(persons, truth)
            progress.advance(task)
        obs, _, _, truncated, _ = world.step(policy.act(obs))
        if truncated.all():
            break
    for u in range(world.n_agents):
        chain.forget(1000 + u)
    return {"policy": f"random, seed {seed}", "steps": steps, "uavs": world.n_agents, "render_ms": _pct(render_ms),
            "overall": overall.report(), "by_altitude": {str(z): by_z[z].report() for z in sorted(by_z)}}


def sweep(chain: Any, seed: int, per_altitude: int, progress: Progress) -> dict:
    """UAV 0 over each of the first ``per_altitude`` survivors at each altitude: one look each (untracked)."""
    world, cam = _world(seed)
    overall, by_z = Tally(), defaultdict(Tally)
    zs = range(1, world.cfg.size_z)
    task = progress.add_task("altitude sweep", total=len(zs) * per_altitude)
    for z in zs:
        for s in range(per_altitude):
            progress.advance(task)
            x, y = (int(v) for v in np.floor(np.asarray(world.survivor_positions)[s]))
            if not _place(world, 0, x, y, z):
                continue
            image, truth, view = cam.render(world, 0)
            persons = chain.run(image)
            overall.add(persons, truth)
            by_z[z].add(persons, truth)
            by_z[z].c["view_cells"] = int(round(view.view_cells))
            by_z[z].c["person_px"] = cam.person_px(view)
    return {"survivors_per_altitude": per_altitude, "overall": overall.report(),
            "by_altitude": {str(z): by_z[z].report() for z in sorted(by_z)}}


# ------------------------------------------------------------------ report
def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(16, 4.6))
    backends = list(report["speed"])
    streams = list(report["speed"][backends[0]])
    width = 0.8 / len(backends)
    for i, be in enumerate(backends):
        xs = [j + (i - (len(backends) - 1) / 2) * width for j in range(len(streams))]
        bars = a.bar(xs, [report["speed"][be][s]["fps"] for s in streams], width=width, label=be)
        a.bar_label(bars, fmt="%.1f", fontsize=7)
    a.axhline(TARGET_FPS, color="red", ls="--", lw=1, label=f"target {TARGET_FPS:g} frames/s")
    a.set_xticks(range(len(streams)), [s.replace("_", "\n") for s in streams], fontsize=8)
    a.set(ylabel="frames/s (whole chain)", title=f"chain speed, {THREADS} threads, {IMGSZ} px")
    a.legend(fontsize=8)

    stages = list(report["speed"][backends[0]]["faces"]["stages_ms"])
    for i, be in enumerate(backends):
        st = report["speed"][be]["faces"]["stages_ms"]
        xs = [j + (i - (len(backends) - 1) / 2) * width for j in range(len(stages))]
        p50 = [st[s]["p50"] for s in stages]
        p99 = [st[s]["p99"] for s in stages]
        b.bar(xs, p50, width=width, label=f"{be} p50")
        b.scatter(xs, p99, marker="_", s=200, color="k", zorder=3, label="p99" if i == 0 else None)
    b.set_xticks(range(len(stages)), stages)
    b.set(ylabel="ms per frame", title="stages on the 'faces' stream (cache on)", yscale="log")
    b.legend(fontsize=8)

    for name, style in (("episode", "o-"), ("sweep", "s--")):
        acc = report["accuracy"][name]["by_altitude"]
        zs = [int(z) for z in acc]
        for key, color in (("recall", "C0"), ("precision", "C1"), ("face_recall", "C2")):
            ys = [acc[str(z)][key] if acc[str(z)][key] is not None else np.nan for z in zs]
            c.plot(zs, ys, style, color=color, label=f"{name} {key}")
    c.set(xlabel="UAV altitude (cells)", ylabel="share", title=f"survivors found (IoU >= {IOU_MATCH:g})",
          ylim=(-0.02, 1.05))
    c.legend(fontsize=7, ncol=2)
    for ax in (a, b, c):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def summary(report: dict) -> Table:
    t = Table(title="perception benchmark")
    t.add_column("what")
    t.add_column("value", justify="right")
    for be, runs in report["speed"].items():
        for name, r in runs.items():
            st = r["stages_ms"]
            stages = ", ".join(f"{k} {v['p50']:.0f}/{v['p99']:.0f}" for k, v in st.items())
            t.add_row(f"{be} {name}: frames/s; stage p50/p99 ms", f"{r['fps']:.1f}; {stages}")
    t.add_row("faster backend (whole chain)", f"{report['faster_backend']} "
              f"(x{report['speedup_fps_faces']:.2f} frames/s with faces, x{report['speedup_detect_p50']:.2f} detect)")
    alone = report["detector_only"]
    t.add_row("detector alone p50/p99 ms", ", ".join(f"{b} {r['detect_ms']['p50']:.1f}/{r['detect_ms']['p99']:.1f}"
                                                      for b, r in alone.items()))
    t.add_row("DetectorConfig default backend", report["default_backend"])
    for name in ("episode", "sweep"):
        o = report["accuracy"][name]["overall"]
        t.add_row(f"{name}: precision / recall / face recall", f"{o['precision']} / {o['recall']} / {o['face_recall']}")
        for z, r in report["accuracy"][name]["by_altitude"].items():
            t.add_row(f"  z={z}: precision / recall / face recall (truth)",
                      f"{r['precision']} / {r['recall']} / {r['face_recall']} ({r['truth']})")
    for k, ok in report["targets"].items():
        t.add_row(k, "-" if ok is None else ("met" if ok else "NOT met"))
    return t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "perception.json")
    p.add_argument("--quick", action="store_true", help="a few frames of each kind (smoke test)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet-wait", type=float, default=None,
                   help="seconds to wait at most for other processes to go quiet before timing (default 600; 0 quick)")
    a = p.parse_args(argv)
    t_start = time.perf_counter()
    n, rounds, steps, per_z = (3, 1, 1, 2) if a.quick else (40, 3, 40, 50)
    from services.perception.chain import Chain, ChainConfig

    report: dict = {"date": datetime.now(UTC).isoformat(timespec="seconds"),
                    "machine": {**machine(), "loadavg_1m": os.getloadavg()[0]}, "quick": a.quick,
                    "config": {"scenario": SCENARIO, "seed": a.seed, "threads": THREADS, "imgsz": IMGSZ,
                               "iou_match": IOU_MATCH, "visible_min": VISIBLE_MIN, "hold_steps": HOLD,
                               "speed_rounds": rounds, "renderer_sha256": renderer_version(),
                               "chain": {k: v for k, v in asdict(ChainConfig()).items() if k != "detector"},
                               "backends": list(BACKENDS)}}
    log.log(f"rendering streams: {n} frames each")
    faces, faces_meta = hover_stream(a.seed, n, faces=True)
    far, far_meta = hover_stream(a.seed, n, faces=False)
    photo, photo_meta = photo_stream(n)
    streams = {"faces": faces, "no_faces": far, "photo_bus": photo}
    report["streams"] = {"faces": faces_meta, "no_faces": far_meta, "photo_bus": photo_meta}
    chains = {}
    for be in BACKENDS:
        t0 = time.perf_counter()
        chains[be] = Chain(ChainConfig(threads=THREADS, detector=DetectorConfig(imgsz=IMGSZ, backend=be)))
        log.log(f"chain with backend {be} built in {time.perf_counter() - t0:.1f} s")
    wait = a.quiet_wait if a.quiet_wait is not None else (0.0 if a.quick else 600.0)
    if wait > 0:
        log.log(f"waiting up to {wait:g} s for the other processes on this machine to go quiet")
        report["machine"]["before_speed"] = wait_quiet(wait)
        log.log(f"before timing: {report['machine']['before_speed']}")
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=log, transient=True) as progress:
        report["detector_only"] = detector_ab(chains, faces + far, rounds, min(wait, 120.0), progress)
        report["speed"] = speed(chains, streams, rounds, min(wait, 120.0), progress)
        default = DetectorConfig().backend
        report["accuracy"] = {"episode": episode(chains[default], a.seed, steps, progress),
                              "sweep": sweep(chains[default], a.seed, per_z, progress)}
    report["accuracy"]["backend"] = default
    sp = report["speed"]
    fps = {be: sp[be]["faces"]["fps"] for be in sp}
    detect = {be: statistics.median(sp[be][s]["stages_ms"]["detect"]["p50"] for s in sp[be]) for be in sp}
    fastest = max(fps, key=fps.__getitem__)
    other = next(be for be in fps if be != fastest)
    alone = {be: report["detector_only"][be]["detect_ms"]["p50"] for be in sp}
    report.update(faster_backend=fastest, default_backend=default,
                  speedup_fps_faces=round(fps[fastest] / fps[other], 3),
                  speedup_detect_p50=round(detect[other] / detect[fastest], 3),
                  faster_detector_alone=min(alone, key=alone.__getitem__),
                  speedup_detector_alone_p50=round(max(alone.values()) / min(alone.values()), 3))
    report["targets"] = {
        f"default backend >= {TARGET_FPS:g} frames/s with faces in view (cache on)":
            None if a.quick else bool(sp[default]["faces"]["fps"] >= TARGET_FPS),
        f"default backend >= {TARGET_FPS:g} frames/s without faces":
            None if a.quick else bool(sp[default]["no_faces"]["fps"] >= TARGET_FPS),
        "default backend is the faster one (whole chain, faces stream)": None if a.quick else default == fastest,
        "default backend is the faster one (detector alone)":
            None if a.quick else default == report["faster_detector_alone"]}
    report["targets_note"] = "10 frames/s from the issue; not judged with --quick"
    report["machine"]["loadavg_1m_end"] = os.getloadavg()[0]
    return finish(report, a.out, "perception.png", plot, summary, t_start)


if __name__ == "__main__":
    sys.exit(main())
