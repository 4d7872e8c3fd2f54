"""Configuration of a physics validation: the air, the sensors, the simulator's rates, the run.

Both are frozen dataclasses whose fields carry their range and doc (``setting``); ``dreus validate
physics`` makes its options from them (``add_field_option``), so a default lives in one place.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from services.common.config import ConfigError, check, setting
from services.physics.quadrotor import PLATFORMS, Platform

DEFAULT_CHECKPOINT = "deploy/models/small-fedavg.pt"


@dataclass(frozen=True)
class PhysicsConfig:
    """What the quadrotors fly in and how they are simulated and controlled."""

    wind_mps: float = setting(0.0, 0.0, 30.0, doc="steady wind in m/s; gusts (Dryden, MIL-F-8785C low "
                              "altitude) scale with it, so 0 is calm air")
    wind_dir_deg: float = setting(30.0, 0.0, 360.0, doc="direction the wind blows towards, degrees from +x")
    gust_scale: float = setting(1.0, 0.0, 5.0, doc="factor on the Dryden gust intensities (0: steady wind only)")
    gps_sigma_m: float = setting(0.0, 0.0, 50.0, doc="std of the GPS position error on each horizontal axis, in m")
    baro_sigma_m: float = setting(0.0, 0.0, 50.0, doc="std of the barometric height error, in m (the height a "
                                  "flight controller holds comes from its barometer, not from GPS)")
    gps_tau_s: float = setting(30.0, 0.1, 3600.0, doc="correlation time of the GPS error (first-order "
                               "Gauss-Markov: a slowly wandering bias, as real GPS errors are)")
    gps_rate_hz: float = setting(10.0, 1.0, 100.0, doc="GPS fixes per second (held between fixes)")
    debris_motion: str = setting("step_end", choices=("step_end", "linear"), doc="debris cubes jump to their next "
                                 "cube at the end of the step, after the UAVs moved (the grid's order), or glide "
                                 "there over the step (a cube a step: 5 m/s on small, ten times the mean drift)")
    platform: str = setting("hummingbird", choices=tuple(PLATFORMS), doc="the quadrotor flown: the AscTec "
                            "Hummingbird (RotorS model, thrust-to-weight 3.42: it flies a 10 m cube in the small "
                            "preset's 2 s) or the 3DR Iris (PX4 SITL model, 1.86: it needs about 3 s)")
    physics_dt: float = setting(0.005, 1e-4, 0.01, doc="MuJoCo time step in s")
    control_hz: float = setting(100.0, 10.0, 1000.0, doc="rate of the position and attitude loops")
    tilt_max_deg: float = setting(0.0, 0.0, 80.0, doc="the flight controller's tilt limit (PX4's MPC_TILTMAX_AIR), "
                                  "at least 10; 0: the platform's (Hummingbird 70, Iris 55). What a platform can "
                                  "use holding its height is acos(1 / (0.85 thrust-to-weight))")
    max_speed_mps: float = setting(0.0, 0.0, 40.0, doc="the flight controller's horizontal speed limit "
                                   "(PX4's MPC_XY_VEL_MAX), at least 1; 0: the platform's (Hummingbird 15, Iris 12)")
    pass_speed: float = setting(0.0, 0.0, 1.0, doc="share of a move's mean speed at which the reference passes "
                                "the target centre (0: stop at every centre)")
    arrive_m: float = setting(1.0, 0.01, 100.0, doc="a move is complete once the UAV is this close to its "
                              "target cube's centre")

    def __post_init__(self) -> None:
        check(self)
        for name, least in (("tilt_max_deg", 10.0), ("max_speed_mps", 1.0)):
            if 0 < getattr(self, name) < least:
                raise ConfigError(f"{name}: {getattr(self, name)} is below {least:g} (0 means the platform's own)")
        ratio = 1.0 / (self.control_hz * self.physics_dt)
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(f"control_hz: {self.control_hz} Hz is not a whole number of {self.physics_dt} s "
                              "physics steps")

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return int(round(1.0 / (self.control_hz * self.physics_dt)))

    @property
    def control_dt(self) -> float:
        return self.substeps * self.physics_dt

    def limits(self, platform: Platform | None = None) -> tuple[float, float]:
        """The tilt limit (degrees) and horizontal speed limit (m/s) flown: the settings, or the platform's
        (``platform``, by default the one ``self.platform`` names)."""
        own = platform or PLATFORMS[self.platform]
        return self.tilt_max_deg or own.tilt_max_deg, self.max_speed_mps or own.max_speed_mps

    def replace(self, **changes: object) -> PhysicsConfig:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class ValidateConfig:
    """One ``dreus validate physics`` run: which swarm, which world, how many episodes."""

    checkpoint: str = setting(DEFAULT_CHECKPOINT, doc="the trained swarm (model.pt) to fly")
    scenario: str = setting("small", doc="preset name (tiny, small, paper) or YAML path; the checkpoint's")
    episodes: int = setting(3, 1, 10_000, doc="episodes, seeds seed, seed + 1, ...")
    seed: int = setting(0, 0, 2**32 - 1, doc="first episode's seed (the grid run uses the same)")
    steps: int = setting(0, 0, 10_000_000, doc="steps per episode; 0 = the scenario's max_steps")
    step_s: float = setting(0.0, 0.0, 60.0, doc="the grid's step duration in s; 0 = the scenario's (2 s on small)")
    gif_uavs: int = setting(4, 0, 1000, doc="UAVs drawn in the animation of the first episode (0: none)")
    gif_frames: int = setting(60, 2, 10_000, doc="frames of that animation")
    quick: bool = setting(False, doc="a seconds-long smoke run: 1 episode of 8 steps, a short animation")
    out: str = setting("", doc="output folder (default runs/physics-SCENARIO[-PLATFORM]-tSTEP-wWIND-gGPS-sSEED)")

    def __post_init__(self) -> None:
        check(self)

    def effective(self) -> ValidateConfig:
        """The run ``--quick`` stands for: one episode of 8 steps and a 6-frame animation."""
        if not self.quick:
            return self
        return dataclasses.replace(self, episodes=1, steps=8, gif_frames=6, gif_uavs=min(self.gif_uavs, 3))
