"""The MuJoCo backend of the simulator seam: quadrotors as free bodies with four filtered thrust actuators.

Each control tick (``control_hz``) reads the true state, makes the GPS fix the controller believes,
runs the cascaded controller (``control``), applies the rotor thrusts and the rotor drag of the
airspeed (``disturbance``), moves the debris, and lets MuJoCo take ``substeps`` physics steps in C.
Debris cubes (mocap bodies) jump to their next cube at the step's last tick, as in the grid (UAVs
move, then debris), or glide there over the step (``debris_motion``). Collisions are contact onsets
of a quadrotor's box with a building, a debris cube, the ground or another quadrotor, plus leaving
the grid's volume. MuJoCo's own renderer needs an OpenGL context (EGL or OSMesa), which these
headless machines do not have, so ``render`` draws with matplotlib (``picture``).
"""

from __future__ import annotations

import numpy as np

from services.physics import picture
from services.physics.config import PhysicsConfig
from services.physics.control import Cascade, Gains, Quintic, ViaQuintic, rotation_matrices
from services.physics.disturbance import Gps, Wind, rotor_drag
from services.physics.quadrotor import PLATFORMS, Platform, mjcf
from services.physics.seam import Layout, StepLog

KINDS = ("building", "debris", "ground", "uav", "boundary")


class MujocoSim:
    """``Simulator`` over MuJoCo for one world of A quadrotors."""

    def __init__(self, cfg: PhysicsConfig, platform: Platform | None = None) -> None:
        """``platform``: the quadrotor flown (by default the one ``cfg.platform`` names)."""
        import mujoco

        self.mj, self.cfg, self.platform = mujoco, cfg, platform or PLATFORMS[cfg.platform]
        self.layout: Layout | None = None

    # ------------------------------------------------------------------ the seam
    def reset(self, layout: Layout, seed: int) -> None:
        mj, cfg = self.mj, self.cfg
        self.layout = layout
        self.model = mj.MjModel.from_xml_string(mjcf(layout, self.platform, cfg.physics_dt))
        self.data = mj.MjData(self.model)
        A = self.n = len(layout.uav_cells)
        self.bodies = np.array([mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_BODY, f"uav{i}") for i in range(A)])
        kind = np.full(self.model.ngeom, -1)
        owner = np.full(self.model.ngeom, -1)
        for g in range(self.model.ngeom):
            name = mj.mj_id2name(self.model, mj.mjtObj.mjOBJ_GEOM, g) or ""
            if name.startswith("uav"):
                kind[g], owner[g] = KINDS.index("uav"), int(name[3:])
            elif name.startswith("debris"):
                kind[g] = KINDS.index("debris")
            elif name.startswith("building"):
                kind[g] = KINDS.index("building")
            elif name == "ground":
                kind[g] = KINDS.index("ground")
        self.geom_kind, self.geom_owner = kind, owner
        streams = np.random.SeedSequence([seed, 21]).spawn(2)
        self.wind = Wind(A, cfg.wind_mps, cfg.wind_dir_deg, cfg.gust_scale, np.random.default_rng(streams[0]))
        self.gps = Gps(A, cfg.gps_sigma_m, cfg.gps_tau_s, cfg.gps_rate_hz, np.random.default_rng(streams[1]),
                       cfg.baro_sigma_m)
        tilt, speed = cfg.limits(self.platform)
        self.ctrl = Cascade(self.platform, A, Gains(tilt_max_deg=tilt, v_horizontal=speed))
        hover = self.platform.mass_kg * 9.81 / 4
        self.data.ctrl[:] = hover
        self.data.act[:] = hover
        mj.mj_forward(self.model, self.data)
        start = layout.centres(layout.uav_cells)
        self._ref = Quintic(start, np.zeros_like(start), np.zeros_like(start), start, np.zeros_like(start), 1.0)
        self._ref_t = 1.0  # the reference is held at its end until the first command
        self._target = start
        self._debris_from = layout.centres(layout.debris_cells)
        self._debris_to, self._debris_s, self._debris_t = self._debris_from, 1.0, 1.0
        self._touching = np.zeros((A, len(KINDS)), dtype=bool)
        self._upset = np.zeros(A, dtype=bool)
        self.t = 0.0
        lo = np.zeros(3)
        X, Y, Z = layout.size
        self._bounds = (lo, np.array([X, Y, Z - 1], dtype=float) * layout.cell_m)

    def set_debris(self, cells: np.ndarray, duration_s: float) -> None:
        self._debris_from = self.data.mocap_pos.copy()
        self._debris_to = self.layout.centres(cells)
        self._debris_s, self._debris_t = float(duration_s), 0.0

    def command(self, waypoints_m: np.ndarray, end_velocity: np.ndarray, via_m: np.ndarray | None = None) -> None:
        """Start a reference from its state now to the waypoints (through ``via_m`` where not NaN, at the
        move's mean velocity), over the next ``advance``."""
        p0, v0, a0 = self._ref.at(self._ref_t)
        wp = np.asarray(waypoints_m, float)
        via = np.full_like(wp, np.nan) if via_m is None else np.asarray(via_m, float)
        self._pending = (p0, v0, a0, wp, np.asarray(end_velocity, float), via)
        self._target = np.asarray(waypoints_m, float)

    def advance(self, duration_s: float, keep_frames: int = 0) -> StepLog:
        mj, cfg, d = self.mj, self.cfg, self.data
        if getattr(self, "_pending", None) is not None:
            p0, v0, a0, wp, v1, via = self._pending
            self._ref = ViaQuintic(p0, v0, a0, wp, v1, duration_s, via, (wp - p0) / duration_s)
            self._ref_t, self._pending = 0.0, None
        A, dt = self.n, cfg.control_dt
        ticks = max(1, int(round(duration_s / dt)))
        tracking = np.empty((ticks, A))
        arrival = np.full(A, np.inf)
        thrust_ns = np.zeros(A)
        onsets = np.zeros((A, len(KINDS)), dtype=np.int64)
        upsets = np.zeros(A, dtype=np.int64)
        keep = set(np.linspace(0, ticks - 1, keep_frames).round().astype(int)) if keep_frames else set()
        trail = []
        qpos = d.qpos.reshape(A, 7)
        qvel = d.qvel.reshape(A, 6)
        lo, hi = self._bounds
        ref = None
        linear = cfg.debris_motion == "linear"
        R = rotation_matrices(qpos[:, 3:])
        for k in range(ticks):
            pos, vel, omega = qpos[:, :3], qvel[:, :3], qvel[:, 3:]
            p_ref, v_ref, a_ref = ref if ref is not None else self._ref.at(self._ref_t)
            believed = self.gps.measure(self.t, pos)
            acc = self.ctrl.desired_acceleration(believed, vel, p_ref, v_ref, a_ref, dt)
            thrusts = self.ctrl.rotor_thrusts(acc, R, omega)
            d.ctrl[:] = thrusts.ravel()
            wind = self.wind.step(dt, pos[:, 2])
            d.xfrc_applied[self.bodies, :3] = rotor_drag(self.platform, vel - wind,
                                                         R, d.actuator_force.reshape(A, 4))
            self._debris_t += dt
            if linear:
                f = min(1.0, self._debris_t / self._debris_s)
                d.mocap_pos[:] = self._debris_from + f * (self._debris_to - self._debris_from)
            elif self._debris_t >= self._debris_s - 1e-9:  # the step's last tick: the grid's debris move
                d.mocap_pos[:] = self._debris_to
            mj.mj_step(self.model, d, nstep=cfg.substeps)
            R = rotation_matrices(qpos[:, 3:])  # the attitude now: for the checks below and the next tick
            self.t += dt
            self._ref_t += dt
            thrust_ns += d.actuator_force.reshape(A, 4).sum(1) * dt
            ref = self._ref.at(self._ref_t)
            err = qpos[:, :3] - ref[0]
            tracking[k] = np.sqrt((err * err).sum(1))
            off = qpos[:, :3] - self._target
            near = (off * off).sum(1) <= cfg.arrive_m**2
            arrival = np.where(near & np.isinf(arrival), (k + 1) * dt, arrival)
            now = self._contacts(R)
            now[:, KINDS.index("boundary")] = ((qpos[:, :3] < lo) | (qpos[:, :3] > hi)).any(1)
            onsets += now & ~self._touching
            self._touching = now
            # a loss of control: turned past 90 degrees, or on the ground (it never lands in flight)
            upset = (R[:, 2, 2] < 0) | now[:, KINDS.index("ground")]
            upsets += upset & ~self._upset
            self._upset = upset
            if k in keep:
                trail.append(qpos[:, :3].copy())
        end = np.linalg.norm(qpos[:, :3] - self._target, axis=1)
        return StepLog(arrival, end, tracking, thrust_ns, {name: onsets[:, i] for i, name in enumerate(KINDS)},
                       np.stack(trail) if trail else None, upsets)

    def poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q = self.data.qpos.reshape(self.n, 7)
        return q[:, :3].copy(), q[:, 3:].copy(), self.data.qvel.reshape(self.n, 6)[:, :3].copy()

    def render(self) -> np.ndarray:
        pos, _, _ = self.poses()
        return picture.scene_rgb(self.layout, pos, self.data.mocap_pos.copy())

    # ------------------------------------------------------------------ contacts
    def _contacts(self, R: np.ndarray) -> np.ndarray:
        """(A, kinds) bool: which kinds of thing each quadrotor's box touches now (``R``: the (A, 3, 3)
        attitudes now).

        Debris is not a rigid body here but a hazard volume, as in the grid, where a strike is counted
        and the UAV flies on: a whole 10 m cube of debris jumping onto a quadrotor's cube would otherwise
        be a 5 m penetration that MuJoCo resolves by ejecting the quadrotor at tens of m/s (it was: out of
        the grid's top in one step). A quadrotor touches debris where its box's axis-aligned bounds
        (rotation included) overlap a debris cube."""
        touching = np.zeros((self.n, len(KINDS)), dtype=bool)
        debris = self.data.mocap_pos
        if len(debris):
            pos = self.data.qpos.reshape(self.n, 7)[:, :3]
            half = np.abs(R) @ (np.asarray(self.platform.box) / 2)  # (A, 3) bounds of the rotated box
            gap = np.abs(pos[:, None, :] - debris[None, :, :]) - self.layout.cell_m / 2 - half[:, None, :]
            touching[:, KINDS.index("debris")] = (gap < 0).all(2).any(1)
        n = self.data.ncon
        if n:
            geom = np.stack([self.data.contact.geom1[:n], self.data.contact.geom2[:n]], 1)
            for a, b in ((0, 1), (1, 0)):
                owner = self.geom_owner[geom[:, a]]
                mine = owner >= 0
                touching[owner[mine], self.geom_kind[geom[mine, b]]] = True
        return touching
