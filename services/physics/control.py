"""The flight controller, as pure numpy over a batch of A quadrotors: no simulator, no I/O.

1. ``Quintic``: the reference from one cube centre to the next, a fifth-order polynomial per axis
   that starts from the previous reference's end state (position, velocity, acceleration, so the
   reference never jumps) and ends at the waypoint with a given velocity and no acceleration. The
   validator passes the move's mean velocity as the end velocity: a run of moves in one direction is
   a steady cruise at cell_m / step_s, and a stop bends the reference past the centre by about a
   tenth of a cube and back, instead of demanding a rest-to-rest move (which a thrust-to-weight of
   1.86 cannot do upwards in 2 s over 10 m).
2. ``Cascade``: a position P loop on the believed (GPS) position and a velocity PI loop (as PX4's
   multicopter position controller) giving a desired acceleration,
   limited in tilt and thrust, turned into a thrust vector; a geometric attitude loop on SO(3)
   (Lee, Leok & McClamroch 2010) giving body torques; a mixer that turns collective thrust and
   torques into four rotor thrusts within [0, max], keeping the collective and scaling the torques.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.physics.quadrotor import G, Platform


class Quintic:
    """A batch of quintic references p(t), t in [0, T], shape (A, 3) per evaluation."""

    def __init__(self, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
                 duration: float, a1: np.ndarray | float = 0.0) -> None:
        T = float(duration)
        d = p1 - p0
        self.T = T
        self.c = np.stack([p0, v0, a0 / 2 + 0 * d,
                           (20 * d - (8 * v1 + 12 * v0) * T - (3 * a0 - a1) * T**2) / (2 * T**3),
                           (-30 * d + (14 * v1 + 16 * v0) * T + (3 * a0 - 2 * a1) * T**2) / (2 * T**4),
                           (12 * d - 6 * (v1 + v0) * T - (a0 - a1) * T**2) / (2 * T**5)])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration of the reference at time t (held after T)."""
        if t >= self.T:  # past the end: the end state, coasting at the end velocity
            p, v, a = self.at(self.T - 1e-12)
            return p + v * (t - self.T), v, a
        c = self.c
        p = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))))
        v = c[1] + t * (2 * c[2] + t * (3 * c[3] + t * (4 * c[4] + t * 5 * c[5])))
        a = 2 * c[2] + t * (6 * c[3] + t * (12 * c[4] + t * 20 * c[5]))
        return p, v, a


class ViaQuintic:
    """Two quintics of T/2 each through a via point per UAV, with the via's velocity and acceleration; where
    ``via`` is NaN the via state is the one-piece quintic's own at T/2, so that UAV's path is unchanged."""

    def __init__(self, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
                 duration: float, via: np.ndarray, via_velocity: np.ndarray) -> None:
        whole = Quintic(p0, v0, a0, p1, v1, duration)
        half = duration / 2
        pm, vm, am = whole.at(half)
        use = np.isfinite(via).all(1)[:, None]
        pm, vm, am = np.where(use, via, pm), np.where(use, via_velocity, vm), np.where(use, 0.0, am)
        self.first = Quintic(p0, v0, a0, pm, vm, half, am)
        self.second = Quintic(pm, vm, am, p1, v1, half)
        self.T, self.half = duration, half

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.first.at(t) if t < self.half else self.second.at(t - self.half)


def rotation_matrices(quat: np.ndarray) -> np.ndarray:
    """(A, 3, 3) rotation matrices (body to world) of (A, 4) unit quaternions (w, x, y, z)."""
    w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    R = np.empty((len(quat), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (A, 3) arrays (np.cross costs ten times as much on small batches)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass(frozen=True)
class Gains:
    """Loop gains: position as natural frequency and damping, attitude likewise (scaled by inertia)."""

    pos_wn: float = 3.0  # rad/s
    pos_zeta: float = 0.9
    pos_ki: float = 2.0  # 1/s^2, on the integral of the velocity error
    v_horizontal: float = 12.0  # m/s: the velocity setpoint's limits
    v_up: float = 8.0
    v_down: float = 8.0
    integral_limit: float = 4.0  # m/s^2 the integral may ask for
    att_wn: float = 12.0
    att_zeta: float = 0.8
    yaw_wn: float = 4.0
    tilt_max_deg: float = 55.0
    thrust_margin: float = 0.85  # of the four rotors' full thrust the position loop may ask for


class Cascade:
    """The cascaded position / attitude controller for A quadrotors of one platform."""

    def __init__(self, platform: Platform, n: int, gains: Gains | None = None) -> None:
        self.p, self.n, self.g = platform, n, gains or Gains()
        g = self.g
        J = np.asarray(platform.inertia)
        wn = np.array([g.att_wn, g.att_wn, g.yaw_wn])
        self.kR, self.kW, self.J = J * wn**2, J * 2 * g.att_zeta * wn, J
        self.kp, self.kd = g.pos_wn**2, 2 * g.pos_zeta * g.pos_wn
        M = platform.mixer()
        self.Minv = np.linalg.inv(M)
        self.integral = np.zeros((n, 3))
        self.t_max = platform.max_thrust
        self.tan_tilt = np.tan(np.radians(g.tilt_max_deg))

    def reset(self) -> None:
        self.integral[:] = 0.0

    def desired_acceleration(self, p_hat: np.ndarray, v_hat: np.ndarray, p_ref: np.ndarray, v_ref: np.ndarray,
                             a_ref: np.ndarray, dt: float) -> np.ndarray:
        """PX4's cascade: a position P loop gives a velocity setpoint (the reference's velocity plus the
        correction, limited so that a UAV far behind does not sprint and overshoot), a velocity PI loop
        gives the acceleration (plus the reference's), limited to what the platform can do: sink at most
        0.7 g, tilt at most ``tilt_max_deg``, and where the thrust vector would exceed the rotors' margin
        the whole demand is scaled along its own direction (a climb does not starve the braking)."""
        g = self.g
        v_sp = v_ref + (self.kp / self.kd) * (p_ref - p_hat)
        h = np.hypot(v_sp[:, 0], v_sp[:, 1])
        v_sp[:, :2] *= np.where(h > g.v_horizontal, g.v_horizontal / np.maximum(h, 1e-9), 1.0)[:, None]
        v_sp[:, 2] = np.clip(v_sp[:, 2], -g.v_down, g.v_up)
        e = v_sp - v_hat
        lim = g.integral_limit / g.pos_ki
        self.integral = np.clip(self.integral + e * dt, -lim, lim)
        a = a_ref + self.kd * e + g.pos_ki * self.integral
        a[:, 2] = np.maximum(a[:, 2], -0.7 * G)
        h = np.hypot(a[:, 0], a[:, 1])
        tilt = (G + a[:, 2]) * self.tan_tilt
        a[:, :2] *= np.where(h > tilt, tilt / np.maximum(h, 1e-9), 1.0)[:, None]
        full = 4 * self.t_max * self.g.thrust_margin / self.p.mass_kg
        n2 = (a * a).sum(1)
        over = (a[:, 0] ** 2 + a[:, 1] ** 2 + (a[:, 2] + G) ** 2) > full**2
        root = np.sqrt(np.maximum(G**2 * a[:, 2] ** 2 - n2 * (G**2 - full**2), 0.0))
        s = (-G * a[:, 2] + root) / np.maximum(n2, 1e-9)
        return a * np.where(over, np.clip(s, 0.0, 1.0), 1.0)[:, None]

    def rotor_thrusts(self, acc: np.ndarray, R: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """(A, 4) rotor thrusts that give the desired (A, 3) acceleration with yaw held at 0, from the
        (A, 3, 3) attitudes and (A, 3) body rates."""
        F = self.p.mass_kg * acc
        F[:, 2] += self.p.mass_kg * G
        Rd = np.empty_like(R)  # columns: desired body x, y, z
        zd = F / np.sqrt((F * F).sum(1))[:, None]
        Rd[:, :, 2] = zd
        n = np.sqrt(zd[:, 1] ** 2 + zd[:, 2] ** 2)
        yy, yz = zd[:, 2] / n, -zd[:, 1] / n  # y_d = z_d x e_x, normalised (its x part is 0)
        Rd[:, 0, 1], Rd[:, 1, 1], Rd[:, 2, 1] = 0.0, yy, yz
        Rd[:, 0, 0] = yy * zd[:, 2] - yz * zd[:, 1]  # x_d = y_d x z_d
        Rd[:, 1, 0] = yz * zd[:, 0]
        Rd[:, 2, 0] = -yy * zd[:, 0]
        E = np.matmul(Rd.transpose(0, 2, 1), R)
        eR = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], 1)
        torque = -self.kR * eR - self.kW * omega + cross(omega, self.J * omega)
        collective = (F * R[:, :, 2]).sum(1)
        return self.mix(collective, torque)

    def mix(self, collective: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """Rotor thrusts for (A,) collective thrusts and (A, 3) torques, within [0, max]: the collective is
        lowered where a rotor would pass full thrust (attitude first, as PX4's mixer does), never raised above
        the demand, and the torques are scaled down where a rotor would still leave [0, max], so a large
        attitude error can cost height but never makes the quadrotor climb."""
        a = self.Minv[:, 0]  # (4,) rotor share of the collective
        b = torque @ self.Minv[:, 1:].T  # (A, 4) rotor part of the torques
        full = 4 * self.t_max
        hi = ((self.t_max - b) / a).min(1)
        c = np.clip(np.minimum(collective, hi), 0.1 * full, full)[:, None]
        base = c * a
        room = np.where(b > 0, (self.t_max - base) / np.maximum(b, 1e-12), base / np.maximum(-b, 1e-12))
        s = np.clip(room.min(1), 0.0, 1.0)[:, None]
        return np.clip(base + s * b, 0.0, self.t_max)
