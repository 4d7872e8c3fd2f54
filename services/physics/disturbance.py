"""What the air and the sensors do to a quadrotor, as pure numpy over a batch of A UAVs.

* ``Wind``: a steady wind plus gusts with the low-altitude Dryden intensities and scales of
  MIL-F-8785C (sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4, L_w = h,
  L_u = L_v = h / (0.177 + 0.000823 h)^1.2, h and L in feet), each component a first-order
  Gauss-Markov process with time constant L / V, so its spectrum is Dryden's longitudinal form
  (the lateral and vertical forms are second order; this is "Dryden-style"). Each UAV has its own
  gust state: at 10 m+ apart and gust scales of 50-150 m they would be partly correlated; independent
  gusts are the harsher assumption for collisions. The steady wind is W20 for the intensities.
* ``Gps``: the position a controller believes is the true one plus an error per axis that is a
  first-order Gauss-Markov process (std ``sigma`` on x and y, the barometer's ``height_sigma`` on z;
  correlation time ``tau``: a wandering bias, not white noise, which a controller would average
  away), sampled at the receiver's rate and held.
  Velocity and attitude are taken as the estimator would give them from Doppler and the IMU: true.
* ``rotor_drag``: the PX4 Gazebo motor model's drag, -c w v_perp per rotor, with w the rotor's speed
  and v_perp the airspeed across its disc: the force wind actually pushes a quadrotor with.
"""

from __future__ import annotations

import numpy as np

from services.physics.quadrotor import Platform

FT = 0.3048


def dryden_low_altitude(altitude_m: np.ndarray, w20_mps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                       np.ndarray]:
    """(sigma_uv, sigma_w, L_uv, L_w) in m/s and m at the given altitudes (at least 3 m), MIL-F-8785C."""
    h = np.maximum(np.asarray(altitude_m, dtype=float), 3.0) / FT
    k = 0.177 + 0.000823 * h
    sigma_w = 0.1 * w20_mps * np.ones_like(h)
    return sigma_w / k**0.4, sigma_w, h / k**1.2 * FT, h * FT


class Wind:
    """Steady wind towards ``direction_deg`` at ``speed`` m/s plus Dryden-style gusts, seeded."""

    def __init__(self, n: int, speed: float, direction_deg: float, gust_scale: float,
                 rng: np.random.Generator) -> None:
        self.n, self.speed, self.scale, self.rng = n, float(speed), float(gust_scale), rng
        d = np.radians(direction_deg)
        self.u = np.array([np.cos(d), np.sin(d), 0.0])  # along the mean wind
        self.v = np.array([-np.sin(d), np.cos(d), 0.0])  # across it
        self.steady = self.speed * self.u
        self.state = np.zeros((n, 3))  # gust (u, v, w) per UAV, in m/s

    def step(self, dt: float, altitude_m: np.ndarray) -> np.ndarray:
        """Advance the gusts by ``dt`` and return the (A, 3) wind velocity in world axes."""
        if self.speed <= 0.0 or self.scale <= 0.0:
            return np.broadcast_to(self.steady, (self.n, 3))
        s_uv, s_w, l_uv, l_w = dryden_low_altitude(altitude_m, self.speed)
        sigma = self.scale * np.stack([s_uv, s_uv, s_w], 1)
        tau = np.stack([l_uv, l_uv, l_w], 1) / max(self.speed, 1.0)
        phi = np.exp(-dt / tau)
        self.state = phi * self.state + sigma * np.sqrt(1.0 - phi**2) * self.rng.standard_normal((self.n, 3))
        g = self.state
        return self.steady + g[:, :1] * self.u + g[:, 1:2] * self.v + g[:, 2:] * np.array([0.0, 0.0, 1.0])


class Gps:
    """GPS position error: first-order Gauss-Markov per axis, held between fixes, seeded."""

    def __init__(self, n: int, sigma: float, tau: float, rate_hz: float, rng: np.random.Generator,
                 height_sigma: float = 0.0) -> None:
        self.sigma = np.array([sigma, sigma, height_sigma], dtype=float)
        self.tau, self.period, self.rng = float(tau), 1.0 / rate_hz, rng
        self.error = self.sigma * rng.standard_normal((n, 3))
        self.next_fix = 0.0

    def measure(self, t: float, true_pos: np.ndarray) -> np.ndarray:
        """The believed (A, 3) positions at sim time ``t`` (a new fix when one is due)."""
        if self.sigma.any() and t >= self.next_fix:
            phi = np.exp(-self.period / self.tau)
            noise = self.rng.standard_normal(self.error.shape)
            self.error = phi * self.error + self.sigma * np.sqrt(1 - phi**2) * noise
            self.next_fix = t + self.period
        return true_pos + self.error


def rotor_drag(platform: Platform, airspeed: np.ndarray, R: np.ndarray, thrusts: np.ndarray) -> np.ndarray:
    """(A, 3) drag force in world axes: -c * sum_i(w_i) * the airspeed's part across the rotor discs, with
    (A, 3) ``airspeed`` = velocity - wind, (A, 3, 3) attitudes and (A, 4) rotor thrusts (w_i from them)."""
    w = np.sqrt(np.maximum(thrusts, 0.0) / platform.motor_constant).sum(1)
    z = R[:, :, 2]
    across = airspeed - np.einsum("ai,ai->a", airspeed, z)[:, None] * z
    return -platform.rotor_drag * w[:, None] * across
