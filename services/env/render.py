"""Pictures of a world: top-down RGB frames (for GIFs and dashboards) and a character map (for logs).

Both read only the world's public views (``pos``, ``debris_positions``, ``survivor_cells``,
``detected``, ``buildings``, ``assessed``, ``reward_map()``, ``covered_map()``, ``radius_by_z``,
``metrics()``), so they work on any object that has them, and never change the world.

Top-down frame, x to the right and y up (forward): free ground shows the shared reward map, light
where a camera passed recently and a darker heat the longer it has been left; ground never covered
is slate blue, so unexplored area stands out from area merely overdue. Buildings are coloured by
damage (minor yellow, moderate orange, severe red), hatched with dark stripes until assessed and
outlined in white once assessed. Debris is a grey square (projected down from any altitude),
survivors small discs at a cell's lower-left (green found, magenta not yet), UAVs discs in a blue
ramp (light = high) with their camera footprint outlined faintly in blue. Markers are stamped with
vectorised numpy indexing (no Python loop over survivors or debris), so a frame takes milliseconds.
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Any

import imageio.v3 as iio
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from services.env.rollout import rollout

SEVERITY_RGB = np.array([(235, 200, 40), (240, 130, 30), (210, 40, 40)], dtype=np.uint8)  # minor..severe
HATCH_RGB = (SEVERITY_RGB * 0.45).astype(np.uint8)  # stripes over a building not yet assessed
OUTLINE_RGB = np.array((255, 255, 255), dtype=np.uint8)  # outline of an assessed building
NEVER_COVERED_RGB = np.array((62, 72, 98), dtype=np.uint8)
HEAT_STOPS = np.array([(245, 243, 232), (232, 178, 96), (100, 58, 36)], dtype=np.float32)  # value 0 .. high
DEBRIS_RGB = np.array((135, 135, 135), dtype=np.uint8)
FOUND_RGB = np.array((30, 200, 60), dtype=np.uint8)
UNFOUND_RGB = np.array((230, 30, 230), dtype=np.uint8)
UAV_LOW_RGB = np.array((20, 45, 150), dtype=np.float32)
UAV_HIGH_RGB = np.array((165, 215, 255), dtype=np.float32)
UAV_RIM_RGB = np.array((10, 10, 25), dtype=np.uint8)
FOOTPRINT_RGB = np.array((40, 110, 230), dtype=np.float32)
HEADER_BG, HEADER_FG = (24, 24, 28), (235, 235, 235)
LINE_PX = 13  # one line of PIL's default font
ANSI_COLUMNS = 80
_ANSI_CHARS = np.array(list(" .123#*o^"))  # by priority: the highest code in a block wins


def auto_cell_px(size_x: int, size_y: int, target_px: int = 640) -> int:
    """Pixels per cell so the map is about ``target_px`` wide (12 -> 48 px, 24 -> 26, 128 -> 5)."""
    return int(np.clip(target_px // max(size_x, size_y), 1, 48))


def heat_scale(cfg: Any) -> float:
    """Reward value drawn at full darkness: half an episode, so overdue cells darken while it runs."""
    return max(10.0, 0.5 * float(cfg.max_steps))


def altitude_rgb(z: np.ndarray, size_z: int) -> np.ndarray:
    """(N, 3) uint8 colour of UAVs at altitudes ``z`` (1..size_z-1): dark blue low, light blue high."""
    f = np.clip((np.asarray(z, dtype=np.float32) - 1) / max(size_z - 2, 1), 0, 1)[:, None]
    return np.rint(UAV_LOW_RGB + f * (UAV_HIGH_RGB - UAV_LOW_RGB)).astype(np.uint8)


def ground_rgb(reward: np.ndarray, covered: np.ndarray, scale: float) -> np.ndarray:
    """(X, Y, 3) uint8 ground colours: heat ramp of the reward value where covered, slate where not."""
    s = np.clip(np.nan_to_num(reward, nan=0.0) / scale, 0, 1) * (len(HEAT_STOPS) - 1)
    i = np.minimum(s.astype(np.intp), len(HEAT_STOPS) - 2)
    f = (s - i)[..., None]
    rgb = np.rint(HEAT_STOPS[i] * (1 - f) + HEAT_STOPS[i + 1] * f).astype(np.uint8)
    rgb[~covered] = NEVER_COVERED_RGB
    return rgb


@lru_cache(maxsize=32)
def _patterns(c: int) -> dict[str, np.ndarray]:
    """Pixel offsets (row, col) inside one c x c cell of each marker shape; cached per cell size."""
    r, q = np.mgrid[0:c, 0:c] + 0.5

    def disc(cr: float, cq: float, rad: float) -> np.ndarray:
        m = (r - cr) ** 2 + (q - cq) ** 2 <= rad**2
        m[min(int(cr), c - 1), min(int(cq), c - 1)] = True  # never empty, even at 1-2 px a cell
        return np.argwhere(m)

    inset, t, period = (max(1, round(0.18 * c)) if c >= 4 else 0), max(1, c // 12), max(2, c // 4)
    sq = np.zeros((c, c), bool)
    sq[inset:c - inset, inset:c - inset] = True
    i, j = np.mgrid[0:c, 0:c]
    return {
        "debris": np.argwhere(sq), "hatch": np.argwhere((i + j) % period < max(1, period // 3)),
        "survivor": disc(int(0.72 * c) + 0.5, int(0.28 * c) + 0.5, 0.2 * c if c >= 8 else 1.2),
        # below 8 px a cell, a UAV is a dark square holding a disc, or it would be lost in the map
        "uav_rim": disc(c / 2, c / 2, 0.38 * c) if c >= 8 else np.argwhere(i >= 0),
        "uav": disc(c / 2, c / 2, 0.38 * c - t if c >= 8 else 0.4 * c),
        "top": np.argwhere(i < t), "bottom": np.argwhere(i >= c - t),
        "left": np.argwhere(j < t), "right": np.argwhere(j >= c - t),
    }


def _stamp(img: np.ndarray, x: np.ndarray, y: np.ndarray, pattern: np.ndarray, rgb: np.ndarray,
           c: int, top: int) -> None:
    """Paint ``pattern`` into the cells (x, y) of ``img`` (later cells over earlier); rgb (3,) or (N, 3)."""
    if len(x) == 0:
        return
    n_rows = (img.shape[0] - top) // c
    rows = top + (n_rows - 1 - np.asarray(y))[:, None] * c + pattern[None, :, 0]
    cols = np.asarray(x)[:, None] * c + pattern[None, :, 1]
    img[rows, cols] = rgb if np.ndim(rgb) == 1 else np.asarray(rgb)[:, None, :]


def _footprints(img: np.ndarray, pos: np.ndarray, radius: np.ndarray, c: int, top: int,
                alpha: float = 0.6) -> None:
    """Blend a one-pixel outline of each UAV's camera footprint into ``img`` (a loop over UAVs only)."""
    H, W = img.shape[0] - top, img.shape[1]
    col = FOOTPRINT_RGB * alpha
    for (x, y, _), r in zip(pos, radius, strict=True):
        c0, c1 = max((x - r) * c, 0), min((x + r + 1) * c, W) - 1
        r0, r1 = top + max(H - (y + r + 1) * c, 0), top + min(H - (y - r) * c, H) - 1
        for sl in (np.s_[r0, c0:c1 + 1], np.s_[r1, c0:c1 + 1], np.s_[r0:r1 + 1, c0], np.s_[r0:r1 + 1, c1]):
            img[sl] = img[sl] * (1 - alpha) + col


@lru_cache(maxsize=8)
def _legend(width: int) -> np.ndarray:
    """The static colour legend strip (LINE_PX high), cached per image width."""
    im = Image.new("RGB", (width, LINE_PX), HEADER_BG)
    d, x = ImageDraw.Draw(im), 4
    items = [("minor", SEVERITY_RGB[0]), ("moderate", SEVERITY_RGB[1]), ("severe", SEVERITY_RGB[2]),
             ("found", FOUND_RGB), ("not found", UNFOUND_RGB), ("debris", DEBRIS_RGB),
             ("UAV low", UAV_LOW_RGB), ("high", UAV_HIGH_RGB), ("never seen", NEVER_COVERED_RGB),
             ("fresh", HEAT_STOPS[0]), ("overdue", HEAT_STOPS[-1])]
    for label, rgb in items:
        d.rectangle((x, 3, x + 8, 11), fill=tuple(int(v) for v in rgb))
        d.text((x + 11, 0), label, fill=HEADER_FG, font=_font())
        x += 16 + int(d.textlength(label, font=_font()))
    return np.asarray(im)


@lru_cache(maxsize=1)
def _font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    return ImageFont.load_default()


def header_lines(world: Any) -> list[str]:
    """The two text lines of the header strip (also the ANSI header, joined)."""
    cfg, m = world.cfg, world.metrics()
    n_b = len(world.assessed)
    return [f"{cfg.name}  t={world.t}/{cfg.max_steps}  {cfg.size_x}x{cfg.size_y}x{cfg.size_z}  "
            f"UAVs {len(world.pos)}  survivors {len(world.detected)}",
            f"coverage {m['coverage_pct']:.1f}%  found {m['survivors_found_pct']:.1f}%  "
            f"collisions {m['collisions']}  assessed {int(np.sum(world.assessed))}/{n_b}  "
            f"reward {m['reward']:.1f}"]


def render_rgb(world: Any, cell_px: int | None = None, header: bool = True) -> np.ndarray:
    """Top-down (H, W, 3) uint8 picture of ``world`` (x right, y up), with a text header if asked.

    Cell (x, y) occupies rows ``top + (Y-1-y)*c .. +c`` and columns ``x*c .. +c``, where ``top`` is
    the header's height (3 * LINE_PX, or 0) and ``c`` is ``cell_px`` (auto: map about 640 px wide).
    """
    cfg, b = world.cfg, world.buildings
    X, Y, top = cfg.size_x, cfg.size_y, 3 * LINE_PX if header else 0
    c = cell_px or auto_cell_px(X, Y)
    ids, sev = np.asarray(b.id_map), np.asarray(b.severity, dtype=np.intp)
    assessed = np.asarray(world.assessed, dtype=bool)
    cell = ground_rgb(world.reward_map(), world.covered_map(), heat_scale(cfg))
    on_b = ids >= 0
    cell[on_b] = SEVERITY_RGB[sev[ids[on_b]]]
    img = np.empty((top + Y * c, X * c, 3), dtype=np.uint8)
    img[top:] = np.repeat(np.repeat(cell.transpose(1, 0, 2)[::-1], c, axis=0), c, axis=1)
    if c >= 8:  # faint grid: darken each cell's last row and column
        view = img[top:]
        view[c - 1::c] = view[c - 1::c] * 0.9
        view[:, c - 1::c] = view[:, c - 1::c] * 0.9
    pats = _patterns(c)
    done = np.zeros_like(on_b)
    done[on_b] = assessed[ids[on_b]]
    bx, by = np.nonzero(on_b & ~done)  # hatch buildings not yet assessed
    _stamp(img, bx, by, pats["hatch"], HATCH_RGB[sev[ids[bx, by]]], c, top)
    if done.any():  # outline assessed buildings: cell sides whose neighbour is another id
        pad = np.pad(ids, 1, constant_values=-2)
        for side, nb in (("left", pad[:-2, 1:-1]), ("right", pad[2:, 1:-1]),
                         ("bottom", pad[1:-1, :-2]), ("top", pad[1:-1, 2:])):
            bx, by = np.nonzero(done & (nb != ids))
            _stamp(img, bx, by, pats[side], OUTLINE_RGB, c, top)
    deb = np.asarray(world.debris_positions).reshape(-1, 3)
    _stamp(img, deb[:, 0], deb[:, 1], pats["debris"], DEBRIS_RGB, c, top)
    pos = np.asarray(world.pos).reshape(-1, 3)
    pos = pos[np.argsort(pos[:, 2], kind="stable")]  # the highest UAV over a column is drawn last
    _footprints(img, pos, np.asarray(world.radius_by_z)[pos[:, 2]], c, top)
    _stamp(img, pos[:, 0], pos[:, 1], pats["uav_rim"], UAV_RIM_RGB, c, top)
    _stamp(img, pos[:, 0], pos[:, 1], pats["uav"], altitude_rgb(pos[:, 2], cfg.size_z), c, top)
    surv, found = np.asarray(world.survivor_cells).reshape(-1, 2), np.asarray(world.detected, bool)[:, None]
    _stamp(img, surv[:, 0], surv[:, 1], pats["survivor"], np.where(found, FOUND_RGB, UNFOUND_RGB), c, top)
    if header:
        im = Image.new("RGB", (img.shape[1], 2 * LINE_PX), HEADER_BG)
        d = ImageDraw.Draw(im)
        for k, line in enumerate(header_lines(world)):
            d.text((4, k * LINE_PX), line, fill=HEADER_FG, font=_font())
        img[:2 * LINE_PX] = np.asarray(im)
        img[2 * LINE_PX:top] = _legend(img.shape[1])
    return img


def ansi_codes(world: Any) -> np.ndarray:
    """(X, Y) int priority code of each cell: index into ``" .123#*o^"``."""
    code = np.where(world.covered_map(), 0, 1).astype(np.int8)
    ids = np.asarray(world.buildings.id_map)
    code[ids >= 0] = 2 + np.asarray(world.buildings.severity, dtype=np.int8)[ids[ids >= 0]]
    surv, found = np.asarray(world.survivor_cells).reshape(-1, 2), np.asarray(world.detected, bool)
    for cells, value in ((np.asarray(world.debris_positions).reshape(-1, 3), 5), (surv[found], 6),
                         (surv[~found], 7), (np.asarray(world.pos).reshape(-1, 3), 8)):
        np.maximum.at(code, (cells[:, 0], cells[:, 1]), value)
    return code


def render_ansi(world: Any, columns: int = ANSI_COLUMNS) -> str:
    """A character map of ``world`` under a header line; top row = largest y.

    ``.`` never-covered ground, space covered, ``1``/``2``/``3`` building by severity, ``#`` debris,
    ``*`` survivor found, ``o`` not found, ``^`` UAV. A grid wider than ``columns`` cells is shown in
    k x k blocks (k = ceil(X / columns)), each showing its most important character, so nothing
    rare (a UAV, a lost survivor) disappears in the downsampling.
    """
    code = ansi_codes(world)
    X, Y = code.shape
    k = max(1, math.ceil(X / columns))
    if k > 1:
        code = np.pad(code, ((0, -X % k), (0, -Y % k)))
        code = code.reshape(code.shape[0] // k, k, code.shape[1] // k, k).max(axis=(1, 3))
    rows = ["".join(row) for row in _ANSI_CHARS[code.T[::-1]]]
    head = "  ".join(header_lines(world)) + (f"  [1 char = {k}x{k} cells]" if k > 1 else "")
    return "\n".join([head, *rows])


def write_gif(frames: list[np.ndarray], path: str | Path, fps: int = 8) -> None:
    """Write frames (same shape, uint8 RGB) as a GIF that loops forever."""
    if not frames:
        raise ValueError("write_gif: no frames")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)


def write_png(frame: np.ndarray, path: str | Path) -> None:
    """Write one uint8 RGB frame as a PNG."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, frame, extension=".png")


def record_episode(world: Any, policy: Any, seed: int, path: str | Path, every: int = 1,
                   max_frames: int = 400, fps: int = 8, cell_px: int | None = None) -> dict:
    """Run one episode from ``reset(seed)`` with ``policy`` and save it as a GIF plus a final PNG.

    Frames are taken at t = 0, every, 2*every, ... and at the last step, so the GIF always ends on
    the final state (with at most ``max_frames`` frames: past the cap only the final one replaces
    the last). The policy is reset with the same seed, so a recording is reproducible. Returns
    ``world.metrics()`` at the end; the PNG sits beside the GIF with the same stem.
    """
    if every < 1 or max_frames < 1:
        raise ValueError(f"record_episode: every and max_frames must be >= 1, got {every}, {max_frames}")
    path, frames = Path(path), []

    def frame(world: Any, info: dict | None) -> None:
        last = world.t >= world.cfg.max_steps
        if info is None or last or (world.t % every == 0 and len(frames) < max_frames):
            if len(frames) == max_frames:  # only the final frame gets past the cap: it replaces the last
                frames.pop()
            frames.append(render_rgb(world, cell_px))

    metrics = rollout(world, policy, seed, frame)
    write_gif(frames, path, fps)
    write_png(frames[-1], path.with_suffix(".png"))
    return metrics
