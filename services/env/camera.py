"""What each UAV's downward camera sees: a BGR frame for the real perception chain, and its ground truth.

The frame is a top-down orthographic view of the UAV's footprint (:class:`services.common.view.GroundView`),
centred on its cell centre and ``max(2 * radius_by_z[z] + 1, min_view_cells)`` cells wide, so the frame
shows exactly the cells the world credits to that camera. On it, in order:

1. the ground: a per-cell colour (earth, rubble, asphalt, ash; seeded, bilinearly blended between cell
   centres by one ``warpAffine``) times a world-anchored noise tile with the look of gravel and rubble,
   built once per scale in physical units (cycles per metre) so it looks the same size from any altitude
   and slides under the camera as it moves;
2. buildings: flat rooftops over their cells, darker and cracked with damage (moderate: cracks; severe:
   cracks, holes, a broken parapet);
3. survivors: photos of real people (:mod:`services.env.sprites`) pasted upright as billboards, their
   feet at the survivor's ground position, far ones (larger y) first so nearer ones overlap them;
4. debris cubes below the UAV, as grey blocks over their cells, drawn last: they hide what is under them.

Scale: a standing survivor is ``person_m * person_scale`` metres tall in ground units. Life size fails
the face stage: with 10 m cells a one-cell 640 px frame has 64 px/m, leaving a face (about 0.11 of a
person's height) some 13 px wide, under the Haar cascade's 24 px window and far under what the emotion
CNN and dlib need. The default, three times life size, gives ~38 px faces and 345 px full-body people
in a one-cell view and 115 px people from a 3-cell view (altitudes 3-5 with the default footprint
slope), just over what YOLO11n-pose finds on textured ground at 640 px (some 100 px). Measured with 4
survivors a frame in view: found 17 of 17 from one cell, 19 of 31 (61%) from three cells; at 2x it was
22 of 23 and 0 of 28, at 2.5x 5 of 29. The world's own detection model gives 0.95 at distance 1 and
0.70 at distance 3, so 3x keeps the real chain's altitude trade-off close to the simulated one. From
5-cell views (altitude 6 and up) people are 69 px and go unseen. The price: people are big next to
buildings and debris.

Cost: everything is uint8 OpenCV (one warp, one multiply per frame) except the alpha blend over each
sprite's own rectangle; the noise tiles, scaled sprites and per-cell colours are cached, so a 640 x 640
frame renders in a few milliseconds. Deterministic: the same (seed, world state) gives the same bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from services.common.config import check, setting
from services.common.view import GroundView
from services.env.config import WorldConfig
from services.env.sprites import load_sprites, scaled_sprite

FACE_MIN_PX = 24  # the Haar cascade's smallest window: a drawn face narrower than this is not counted as one
UNIT = 128  # the value 1.0 of the uint8 multiplicative tiles (cv2.multiply(..., scale=1 / UNIT))
# ground palette (BGR): earth, dusty rubble, asphalt, ash, dry grass; and how often each is drawn
GROUND_BGR = np.array([(70, 98, 122), (124, 136, 146), (78, 74, 72), (92, 96, 102), (78, 116, 118)], dtype=np.float32)
GROUND_P = np.array([0.3, 0.3, 0.15, 0.15, 0.1])
ROOF_BGR = np.array([(150, 152, 156), (70, 92, 160), (64, 62, 60), (120, 130, 134), (96, 116, 132)], dtype=np.float32)
SEVERITY_SHADE = np.array([1.0, 0.88, 0.75], dtype=np.float32)  # roof brightness by damage
DEBRIS_BGR = np.array((112, 116, 120), dtype=np.float32)
TEXTURE = (0.10, 0.06, 0.02)  # ground noise amplitudes: coarse (clouds of dirt), stones, colour
PX_CUTOFF = 0.25  # cycles per px: no texture finer than this, whatever the scale
_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


@dataclass(frozen=True)
class CameraConfig:
    """The camera's frame and how people are drawn in it (see the module docstring for the scale)."""

    width: int = setting(640, 32, 8192, doc="frame width px")
    height: int = setting(640, 32, 8192, doc="frame height px")
    person_m: float = setting(1.8, 0.1, 5.0, doc="height of a standing person, metres")
    person_scale: float = setting(3.0, 0.1, 20.0, doc="survivors are drawn this many times life size")
    jpeg_quality: int = setting(85, 1, 100)
    min_view_cells: float = setting(1.0, 0.01, 1e4, doc="the narrowest ground shown, in cells")

    def __post_init__(self) -> None:
        check(self)


@dataclass
class CameraTruth:
    """What is really in a frame, for evaluation only (never given to the chain).

    ``ids`` (K,) int64 survivor ids (index in the world's survivor arrays); ``boxes`` (K, 4) float32 xyxy
    px of the drawn person, clipped to the frame; ``ground`` (K, 2) float64 true ground position in cells;
    ``face`` (K,) bool: the drawn sprite shows a frontal face at least 24 px wide, inside the frame and
    mostly clear of debris; ``visible`` (K,) float32: the share of the person box inside the frame and not
    hidden by debris. Rows are in drawing order (far to near).
    """

    ids: np.ndarray
    boxes: np.ndarray
    ground: np.ndarray
    face: np.ndarray
    visible: np.ndarray

    @classmethod
    def empty(cls) -> CameraTruth:
        return cls(np.zeros(0, np.int64), np.zeros((0, 4), np.float32), np.zeros((0, 2)), np.zeros(0, bool),
                   np.zeros(0, np.float32))

    def __len__(self) -> int:
        return len(self.ids)


def mix64(seed: int, ids: np.ndarray, salt: int = 0) -> np.ndarray:
    """(n,) uint64 hash of (seed, id, salt): splitmix64, vectorised. Pure.

    Stands in for ``np.random.default_rng([seed, id])`` per survivor: the same (seed, id) always gives the
    same value, whatever else is in the frame, at a fraction of a microsecond per id.
    """
    with np.errstate(over="ignore"):
        s = np.uint64(int(seed) & 0xFFFFFFFFFFFFFFFF) * np.uint64(0xD1B54A32D192ED03)
        x = np.asarray(ids).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + s + np.uint64(salt)
        for shift, mul in ((30, 0xBF58476D1CE4E5B9), (27, 0x94D049BB133111EB)):
            x = (x ^ (x >> np.uint64(shift))) * np.uint64(mul)
        return (x ^ (x >> np.uint64(31))) & _M64


def appearance(seed: int, ids: np.ndarray, n_sprites: int) -> tuple[np.ndarray, np.ndarray]:
    """Sprite index (n,) and horizontal flip (n,) bool of survivors ``ids`` in the episode ``seed``. Pure."""
    h = mix64(seed, ids, 1)
    return (h % np.uint64(n_sprites)).astype(np.intp), ((h >> np.uint64(40)) & np.uint64(1)).astype(bool)


def _band_noise(rng: np.random.Generator, f_px: np.ndarray, px_per_m: float, lo: float, hi: float,
                power: float) -> np.ndarray:
    """(T, T) float32 periodic noise, unit std, with a spectrum ~ f^-power from ``lo`` to ``hi`` cycles per metre.

    ``f_px``: the (T, T // 2 + 1) radial frequencies (cycles per px) of a real 2-D FFT. Random complex
    coefficients are shaped and inverted: one inverse FFT, periodic by construction (so tiles wrap
    seamlessly), and in physical units, so the texture has the same size in metres at every altitude.
    """
    f = f_px * np.float32(px_per_m)
    with np.errstate(divide="ignore"):
        amp = np.where(f > 0, f ** np.float32(-power), np.float32(0))
    amp *= -np.expm1(-((f / np.float32(lo)) ** 2))
    amp *= np.exp(-((f / np.float32(hi)) ** 2) - (f_px / np.float32(PX_CUTOFF)) ** 2)
    coef = rng.standard_normal(f.shape, dtype=np.float32) + 1j * rng.standard_normal(f.shape, dtype=np.float32)
    n = np.fft.irfft2(coef * amp, s=(f.shape[0], f.shape[0])).astype(np.float32)
    n -= n.mean()
    return n / max(float(n.std()), 1e-12)


@dataclass(frozen=True)
class _Tiles:
    """World-anchored periodic textures of one scale, padded by a frame so any frame is one slice."""

    period: int
    noise: np.ndarray  # (T + H, T + W, 3) uint8, UNIT = 1: gravel and rubble brightness
    cracks: np.ndarray  # (T + H, T + W) uint8, UNIT = 1: thin dark lines
    holes: np.ndarray  # (T + H, T + W) uint8, UNIT = 1: dark blotches


@lru_cache(maxsize=8)
def _tiles(px_per_m: float, width: int, height: int) -> _Tiles:
    """The textures at ``px_per_m``; seed-independent (a seed only shifts where the frame cuts them).

    Built once per scale, i.e. per altitude: a few FFTs of a 1024 px tile, some 100-200 ms.
    """
    T = max(1024, 256 * math.ceil(max(width, height) / 256))
    rng = np.random.default_rng(20240601)
    f_px = np.hypot(np.fft.rfftfreq(T)[None, :], np.fft.fftfreq(T)[:, None]).astype(np.float32)
    coarse = _band_noise(rng, f_px, px_per_m, 0.15, 6.0, 1.0)
    stones = np.tanh(2.5 * _band_noise(rng, f_px, px_per_m, 2.5, 12.0, 0.0))
    chroma = _band_noise(rng, f_px, px_per_m, 0.5, 4.0, 0.5)
    grey = 1.0 + TEXTURE[0] * coarse + TEXTURE[1] * stones
    noise = np.stack([grey - TEXTURE[2] * chroma, grey, grey + TEXTURE[2] * chroma], axis=-1)
    ridge = np.abs(_band_noise(rng, f_px, px_per_m, 0.2, 0.9, 0.5))
    # ~5% of the area: |n| under its 5% quantile, which for unit-std Gaussian noise is about 0.063
    cracks = 1.0 - 0.75 * np.clip(1.5 - ridge / 0.063, 0.0, 1.0)
    blot = _band_noise(rng, f_px, px_per_m, 0.2, 1.0, 1.0)
    holes = 1.0 - 0.65 * np.clip((blot - 1.0) / 0.4, 0.0, 1.0)

    def pack(a: np.ndarray) -> np.ndarray:
        u8 = np.clip(a * UNIT + 0.5, 0, 255).astype(np.uint8)
        out = np.concatenate([u8, u8[:height]], axis=0)
        out = np.concatenate([out, out[:, :width]], axis=1)
        out.setflags(write=False)
        return out

    return _Tiles(T, pack(noise), pack(cracks), pack(holes))


@lru_cache(maxsize=16)
def _cell_colours(seed: int, size_x: int, size_y: int) -> np.ndarray:
    """(Y, X, 3) uint8 BGR colour of each ground cell (row = y), from the seed: the per-cell variation."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFFFFFFFFFF, 0xC0C0])
    kind = rng.choice(len(GROUND_BGR), size=(size_y, size_x), p=GROUND_P)
    shade = rng.uniform(0.85, 1.12, (size_y, size_x, 1))
    out = np.clip(np.rint(GROUND_BGR[kind] * shade), 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


def _span(a: float, b: float, n: int) -> tuple[int, int]:
    """Pixel range [lo, hi) of the continuous interval [a, b), clipped to [0, n)."""
    return max(int(round(a)), 0), min(int(round(b)), n)


class Camera:
    """Renders each UAV's downward camera frame of a world, with the ground truth of who is in it.

    ``world`` is a :class:`~services.env.world.World` or a :class:`~services.env.views.WorldView`: the
    renderer reads ``pos``, ``radius_by_z``, ``cfg``, ``buildings``, ``debris_positions`` and
    ``survivor_positions``, and never changes it. For a batched World, ``uav`` is the global agent index
    (agent e * uavs + i is UAV i of world e). ``seed`` fixes the episode's look: the ground colours, where
    the textures are cut, and each survivor's sprite and mirroring (stable for the whole episode).
    """

    def __init__(self, cfg: CameraConfig, world_cfg: WorldConfig, seed: int) -> None:
        if not isinstance(cfg, CameraConfig):
            raise ValueError(f"cfg: expected a CameraConfig, got {type(cfg).__name__}")
        if not isinstance(world_cfg, WorldConfig):
            raise ValueError(f"world_cfg: expected a WorldConfig, got {type(world_cfg).__name__}")
        self.cfg, self.world_cfg = cfg, world_cfg
        self.n_sprites = len(load_sprites())
        self.reset(seed)

    def reset(self, seed: int) -> None:
        """A new episode: new survivor appearances, ground colours and texture offsets."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed: expected an integer, got {seed!r}")
        self.seed = int(seed)
        off = mix64(self.seed, np.arange(2), 7)
        self._offset = (int(off[0] % np.uint64(1 << 20)), int(off[1] % np.uint64(1 << 20)))

    # ------------------------------------------------------------------ geometry
    def _local(self, world: Any, uav: int) -> tuple[Any, int]:
        """(one world, local UAV index): a batched World is resolved to the world of agent ``uav``."""
        if isinstance(uav, bool) or not isinstance(uav, (int, np.integer)):
            raise ValueError(f"uav: expected an integer, got {uav!r}")
        if getattr(world, "n_envs", 1) > 1:
            if not 0 <= uav < world.n_agents:
                raise IndexError(f"uav: {uav} is not in [0, {world.n_agents})")
            e, uav = divmod(int(uav), world.uavs_per_env)
            world = world.env(e)
        n = len(world.pos)
        if not 0 <= uav < n:
            raise IndexError(f"uav: {uav} is not in [0, {n})")
        c, w = world.cfg, self.world_cfg
        if (c.size_x, c.size_y, c.size_z, c.cell_m) != (w.size_x, w.size_y, w.size_z, w.cell_m):
            raise ValueError(f"world: its grid {c.size_x}x{c.size_y}x{c.size_z} of {c.cell_m} m cells is not "
                             f"the camera's {w.size_x}x{w.size_y}x{w.size_z} of {w.cell_m} m")
        return world, int(uav)

    def view(self, world: Any, uav: int) -> GroundView:
        """The ground UAV ``uav`` sees: centred on its cell centre, its footprint wide (at least ``min_view_cells``)."""
        world, uav = self._local(world, uav)
        x, y, z = (int(v) for v in np.asarray(world.pos)[uav])
        cells = max(2.0 * float(np.asarray(world.radius_by_z)[z]) + 1.0, self.cfg.min_view_cells)
        return GroundView(x + 0.5, y + 0.5, cells, self.cfg.width, self.cfg.height)

    def person_px(self, view: GroundView) -> int:
        """Height in px of a standing survivor in ``view`` (capped at twice the frame's height: tiny cells)."""
        px_per_m = view.px_per_cell / self.world_cfg.cell_m
        return int(min(round(self.cfg.person_m * self.cfg.person_scale * px_per_m), 2 * self.cfg.height))

    # ------------------------------------------------------------------ drawing
    def render(self, world: Any, uav: int) -> tuple[np.ndarray, CameraTruth, GroundView]:
        """UAV ``uav``'s frame: (BGR uint8 (H, W, 3), who is really in it, the ground it shows)."""
        world, uav = self._local(world, uav)
        gv = self.view(world, uav)
        z = int(np.asarray(world.pos)[uav, 2])
        W, H, s = gv.width, gv.height, gv.px_per_cell
        tiles = _tiles(round(s / self.world_cfg.cell_m, 6), W, H)
        # world-anchored cut of the tiles: tile px (col, row) of frame px (0, 0)
        c0 = (int(round(gv.cx * s - W / 2)) + self._offset[0]) % tiles.period
        r0 = (int(round(-gv.cy * s - H / 2)) + self._offset[1]) % tiles.period
        cut = np.s_[r0:r0 + H, c0:c0 + W]
        img = self._ground(gv, tiles.noise[cut])
        self._roofs(img, world.buildings, gv, tiles, cut)
        deb = self._debris_rects(np.asarray(world.debris_positions).reshape(-1, 3), z, gv)
        covered = None
        if len(deb):
            mask = np.zeros((H, W), np.uint8)
            for u0, v0, u1, v1, _ in deb:
                mask[v0:v1, u0:u1] = 1
            covered = cv2.integral(mask)
        truth = self._survivors(img, np.asarray(world.survivor_positions, dtype=np.float64).reshape(-1, 2),
                                gv, covered)
        if deb:  # the debris' own cut of the tiles, half a period away, so blocks don't repeat the ground under them
            half = tiles.period // 2
            r1, c1 = (r0 + half) % tiles.period, (c0 + half) % tiles.period
            other = np.s_[r1:r1 + H, c1:c1 + W]
            self._draw_debris(img, deb, tiles.noise[other], tiles.cracks[other], s)
        return img, truth, gv

    def _ground(self, gv: GroundView, noise: np.ndarray) -> np.ndarray:
        """Per-cell colours, bilinear between cell centres (reflected past the grid), times the noise."""
        colours = _cell_colours(self.seed, self.world_cfg.size_x, self.world_cfg.size_y)
        k = 1.0 / gv.px_per_cell
        # dst px (u, v) -> src (col, row) = (x - 0.5, y - 0.5) of the ground point at the pixel's centre
        M = np.array([[k, 0.0, gv.cx + (0.5 - gv.width / 2) * k - 0.5],
                      [0.0, -k, gv.cy - (0.5 - gv.height / 2) * k - 0.5]])
        base = cv2.warpAffine(colours, M, (gv.width, gv.height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REFLECT_101)
        return cv2.multiply(base, noise, scale=1.0 / UNIT)

    def _roofs(self, img: np.ndarray, b: Any, gv: GroundView, tiles: _Tiles, cut: tuple) -> None:
        """Each building in view as a flat roof over its cells: seeded material, shaded and cracked by damage."""
        if len(b) == 0:
            return
        x0, y0, x1, y1 = gv.bounds
        bx0, by0 = np.asarray(b.x0, np.float64), np.asarray(b.y0, np.float64)
        bx1, by1 = bx0 + np.asarray(b.width), by0 + np.asarray(b.depth)
        seen = np.flatnonzero((bx1 > x0) & (bx0 < x1) & (by1 > y0) & (by0 < y1))
        if not seen.size:
            return
        H, W = img.shape[:2]
        noise, cracks, holes = tiles.noise[cut], tiles.cracks[cut], tiles.holes[cut]
        sev = np.asarray(b.severity, np.intp)[seen]
        h = mix64(self.seed, seen, 3)
        colour = ROOF_BGR[(h % np.uint64(len(ROOF_BGR))).astype(np.intp)]
        colour = colour * SEVERITY_SHADE[sev][:, None] * (0.92 + 0.16 * ((h >> np.uint64(32)) % np.uint64(64))
                                                          [:, None].astype(np.float32) / 64)
        tl = gv.to_pixels(np.stack([bx0[seen], by1[seen]], 1))
        br = gv.to_pixels(np.stack([bx1[seen], by0[seen]], 1))
        rim = max(1, int(round(0.4 * gv.px_per_cell / self.world_cfg.cell_m)))  # a 0.4 m parapet
        for i in range(len(seen)):
            u0, u1 = _span(tl[i, 0], br[i, 0], W)
            v0, v1 = _span(tl[i, 1], br[i, 1], H)
            if u1 <= u0 or v1 <= v0:
                continue
            roi = img[v0:v1, u0:u1]
            flat = np.empty_like(roi)
            flat[:] = np.clip(np.rint(colour[i]), 0, 255).astype(np.uint8)
            textured = cv2.multiply(flat, noise[v0:v1, u0:u1], scale=1.0 / UNIT)
            roof = cv2.addWeighted(textured, 0.6, flat, 0.4, 0.0)
            if sev[i] >= 1:
                dark = cracks[v0:v1, u0:u1] if sev[i] == 1 else np.minimum(cracks[v0:v1, u0:u1], holes[v0:v1, u0:u1])
                roof = cv2.multiply(roof, cv2.merge([dark, dark, dark]), scale=1.0 / UNIT)
            # the parapet: a darker rim inside the roof's edge (the roof is clipped to the frame, the rim with it)
            edge = cv2.multiply(roof, np.full_like(roof, int(0.55 * UNIT)), scale=1.0 / UNIT)
            rim_mask = np.zeros(roof.shape[:2], bool)
            ru0, rv0 = int(round(tl[i, 0])) - u0, int(round(tl[i, 1])) - v0  # the unclipped roof, in roi px
            ru1, rv1 = int(round(br[i, 0])) - u0, int(round(br[i, 1])) - v0
            for sl in (np.s_[max(rv0, 0):max(rv0 + rim, 0), :], np.s_[max(rv1 - rim, 0):max(rv1, 0), :],
                       np.s_[:, max(ru0, 0):max(ru0 + rim, 0)], np.s_[:, max(ru1 - rim, 0):max(ru1, 0)]):
                rim_mask[sl] = True
            if sev[i] == 2:  # a collapsed stretch of the top parapet
                third = (ru1 - ru0) // 3
                rim_mask[max(rv0, 0):max(rv0 + rim, 0), max(ru0 + third, 0):max(ru0 + 2 * third, 0)] = False
            roof[rim_mask] = edge[rim_mask]
            roi[:] = roof

    def _debris_rects(self, debris: np.ndarray, z: int, gv: GroundView) -> list[tuple[int, int, int, int, int]]:
        """Pixel rectangles (u0, v0, u1, v1, altitude) of the debris cubes below altitude ``z`` in view, low first."""
        if not len(debris):
            return []
        below = debris[debris[:, 2] < z]
        inset = 0.04
        tl = gv.to_pixels(below[:, :2] + np.array([inset, 1.0 - inset]))
        br = gv.to_pixels(below[:, :2] + np.array([1.0 - inset, inset]))
        out = []
        for i in np.argsort(below[:, 2], kind="stable"):
            u0, u1 = _span(tl[i, 0], br[i, 0], gv.width)
            v0, v1 = _span(tl[i, 1], br[i, 1], gv.height)
            if u1 > u0 and v1 > v0:
                out.append((u0, v0, u1, v1, int(below[i, 2])))
        return out

    def _draw_debris(self, img: np.ndarray, rects: list, noise: np.ndarray, cracks: np.ndarray, px_per_cell: float
                     ) -> None:
        """Cracked grey slabs, lit from the top left (a light top and left rim, a dark bottom and right one, each
        5% of a cell of ``px_per_cell`` px), outlined; higher (nearer) cubes lighter. Lowest first, so higher
        ones cover lower ones."""
        for u0, v0, u1, v1, dz in rects:
            shade = 0.8 + 0.25 * dz / max(self.world_cfg.size_z - 1, 1)
            flat = np.empty((v1 - v0, u1 - u0, 3), np.uint8)
            flat[:] = np.clip(np.rint(DEBRIS_BGR * shade), 0, 255).astype(np.uint8)
            block = cv2.multiply(flat, noise[v0:v1, u0:u1], scale=1.0 / UNIT)
            c = cracks[v0:v1, u0:u1]
            block = cv2.multiply(block, cv2.merge([c, c, c]), scale=1.0 / UNIT)
            t = min(max(1, int(round(0.05 * px_per_cell))), (v1 - v0) // 3, (u1 - u0) // 3)
            if t > 0:
                rim = np.zeros(block.shape[:2], np.int16)
                rim[:t], rim[:, :t] = 28, 28
                rim[-t:], rim[:, -t:] = -32, -32
                block = np.clip(block + rim[:, :, None], 0, 255).astype(np.uint8)
            cv2.rectangle(block, (0, 0), (block.shape[1] - 1, block.shape[0] - 1), (40, 40, 42), 1)
            img[v0:v1, u0:u1] = block

    def _survivors(self, img: np.ndarray, pos: np.ndarray, gv: GroundView, covered: np.ndarray | None
                   ) -> CameraTruth:
        """Paste the survivors in view, far (large y) first; their truth, clipped boxes and visibility."""
        if not len(pos):
            return CameraTruth.empty()
        person = self.person_px(gv)
        if person < 4:
            return CameraTruth.empty()
        H, W = img.shape[:2]
        x0, y0, x1, y1 = gv.bounds
        # a billboard rises from its feet up the frame (towards larger y), at most about a person high and wide:
        # feet below the frame's bottom edge can still show a head; feet past its top edge show nothing
        reach = person / gv.px_per_cell
        ids = np.flatnonzero((pos[:, 0] > x0 - reach) & (pos[:, 0] < x1 + reach)
                             & (pos[:, 1] > y0 - reach) & (pos[:, 1] < y1 + 0.2 * reach))
        if not ids.size:
            return CameraTruth.empty()
        ids = ids[np.lexsort((ids, -pos[ids, 1]))]
        sprite, flip = appearance(self.seed, ids, self.n_sprites)
        feet = gv.to_pixels(pos[ids])
        keep, boxes, vis, faces = [], [], [], []
        for k, sid in enumerate(ids):
            sp = scaled_sprite(int(sprite[k]), bool(flip[k]), person)
            h, w = sp.inv.shape[:2]
            left = int(round(feet[k, 0] - sp.anchor[0]))
            top = int(round(feet[k, 1] - sp.anchor[1]))
            au, av = left + sp.anchor[0], top + sp.anchor[1]  # the feet as drawn
            box = np.array([au + sp.box[0], av + sp.box[1], au + sp.box[2], av + sp.box[3]])
            clip = np.clip(box, 0, [W, H, W, H])
            if clip[2] <= clip[0] or clip[3] <= clip[1]:
                continue
            u0, v0, u1, v1 = max(left, 0), max(top, 0), min(left + w, W), min(top + h, H)
            if u1 > u0 and v1 > v0:
                roi = img[v0:v1, u0:u1]
                src = np.s_[v0 - top:v1 - top, u0 - left:u1 - left]
                roi[:] = np.clip(roi * sp.inv[src] + sp.premult[src] + 0.5, 0, 255).astype(np.uint8)
            area = float((box[2] - box[0]) * (box[3] - box[1]))
            vis.append(max(self._clear(clip, covered), 0.0) / area)
            face = False
            if sp.face is not None and sp.face_px >= FACE_MIN_PX:
                f = np.array([au + sp.face[0], av + sp.face[1], au + sp.face[2], av + sp.face[3]])
                inside = f[0] >= 0 and f[1] >= 0 and f[2] <= W and f[3] <= H
                face = bool(inside and self._clear(f, covered) >= 0.5 * (f[2] - f[0]) * (f[3] - f[1]))
            keep.append(sid)
            boxes.append(clip)
            faces.append(face)
        if not keep:
            return CameraTruth.empty()
        idx = np.array(keep, np.int64)
        return CameraTruth(idx, np.array(boxes, np.float32), pos[idx].copy(), np.array(faces, bool),
                           np.clip(np.array(vis, np.float32), 0, 1))

    @staticmethod
    def _clear(box: np.ndarray, covered: np.ndarray | None) -> float:
        """Area (px) of ``box`` (inside the frame) not under debris, from the debris mask's integral image."""
        area = float((box[2] - box[0]) * (box[3] - box[1]))
        if covered is None:
            return area
        u0, v0 = int(round(box[0])), int(round(box[1]))
        u1, v1 = int(round(box[2])), int(round(box[3]))
        hidden = float(covered[v1, u1] - covered[v0, u1] - covered[v1, u0] + covered[v0, u0])
        return area - hidden

    def encode(self, image: np.ndarray) -> bytes:
        """The frame as JPEG bytes (``cv2.imencode`` at ``jpeg_quality``)."""
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
        if not ok:
            raise ValueError("image: cv2.imencode could not encode it as JPEG")
        return buf.tobytes()


