"""The quadrotor: a real platform's parameters, cited, and the MJCF model of a world built from them.

The platform is the 3DR Iris as PX4 models it for software-in-the-loop flight (PX4-SITL_gazebo-classic,
``models/iris/iris.sdf.jinja``): base link 1.5 kg with inertia diag(0.029125, 0.029125, 0.055225) kg m^2,
four 5 g rotors at (+-0.13, -+0.22 / +-0.20, 0.023) m, an IMU (15 g) and a GPS (10 g); each motor
gives thrust ``motorConstant * w^2`` with motorConstant 5.84e-6 N s^2 and w up to maxRotVelocity
1100 rad/s (7.07 N), a yaw moment of momentConstant 0.06 m times its thrust, spin-up / spin-down time
constants 0.0125 / 0.025 s (one 0.02 s first-order lag here), and rotor drag of rotorDragCoefficient
1.75e-4 N per (m/s of airspeed across the disc) per (rad/s). Its collision box is 0.47 x 0.47 x 0.11 m.
Thrust-to-weight is 28.3 N / (1.545 kg g) = 1.86: at most about 57 degrees of tilt while holding height.

A second platform, for the grid's shorter steps: the AscTec Hummingbird as ETH Zurich's RotorS simulator
models it (ethz-asl/rotors_simulator, ``rotors_description/urdf/hummingbird.xacro``, its properties
"taken from Novel Dynamic Inversion Architecture Design for Quadrocopter Control", Wang et al.): body
0.68 kg with inertia diag(0.007, 0.007, 0.012) kg m^2, four 9 g rotors in a "+" at 0.17 m (front and
back clockwise, left and right counter-clockwise), motor constant 8.54858e-6 N s^2 up to 838 rad/s
(6.0 N each), moment constant 0.016 m, time constants 0.0125 / 0.025 s, rotor drag coefficient
8.06428e-5. Thrust-to-weight 24.0 N / (0.716 kg g) = 3.42. Its collision box is the rotor discs'
extent (0.1 m radius beyond the arms: 0.54 x 0.54 m) by the body's 0.12 m height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.physics.seam import Layout

G = 9.81


@dataclass(frozen=True)
class Platform:
    """A quadrotor's mass properties, rotor geometry, motor limits and the flight controller's limits it
    is flown with (the 3DR Iris by default)."""

    name: str = "3DR Iris (PX4 SITL Gazebo model)"
    source: str = "PX4/PX4-SITL_gazebo-classic models/iris/iris.sdf.jinja"
    mass_kg: float = 1.5 + 4 * 0.005 + 0.015 + 0.010  # base, rotors, IMU, GPS
    inertia: tuple[float, float, float] = (0.029125, 0.029125, 0.055225)
    #: rotor positions (x forward, y left, z up) in m and spin (+1 ccw seen from above: its drag torque is -z)
    rotors: tuple = ((0.13, -0.22, 0.023), (-0.13, 0.20, 0.023), (0.13, 0.22, 0.023), (-0.13, -0.20, 0.023))
    spin: tuple = (1, 1, -1, -1)
    motor_constant: float = 5.84e-6  # N / (rad/s)^2
    max_rot_velocity: float = 1100.0  # rad/s
    moment_constant: float = 0.06  # m: yaw moment per N of thrust
    motor_tau_s: float = 0.02  # between the model's 0.0125 s up and 0.025 s down
    rotor_drag: float = 1.75e-4  # N / (m/s) / (rad/s)
    box: tuple[float, float, float] = (0.47, 0.47, 0.11)
    #: the flight controller's limits it is flown with (PX4's MPC_TILTMAX_AIR and MPC_XY_VEL_MAX): the Iris
    #: holds its height up to acos(1 / (0.85 x 1.86)) = 51 degrees of tilt, the Hummingbird up to 70
    tilt_max_deg: float = 55.0
    max_speed_mps: float = 12.0

    @property
    def max_thrust(self) -> float:
        """Thrust of one rotor at full speed, N."""
        return self.motor_constant * self.max_rot_velocity**2

    @property
    def thrust_to_weight(self) -> float:
        return 4 * self.max_thrust / (self.mass_kg * G)

    @property
    def arm_m(self) -> float:
        """Mean distance of the rotors from the centre."""
        return float(np.mean([np.hypot(x, y) for x, y, _ in self.rotors]))

    def mixer(self) -> np.ndarray:
        """(4, 4) matrix from rotor thrusts to (collective thrust, roll, pitch, yaw torque)."""
        r = np.asarray(self.rotors)
        s = np.asarray(self.spin, dtype=float)
        return np.stack([np.ones(4), r[:, 1], -r[:, 0], -s * self.moment_constant])

    def describe(self) -> dict:
        """The parameters a report states, with their source."""
        return {"platform": self.name, "source": self.source, "mass_kg": round(self.mass_kg, 4),
                "inertia_kg_m2": list(self.inertia), "arm_m": round(self.arm_m, 4),
                "max_thrust_per_rotor_n": round(self.max_thrust, 3),
                "thrust_to_weight": round(self.thrust_to_weight, 3), "motor_tau_s": self.motor_tau_s,
                "moment_constant_m": self.moment_constant, "rotor_drag": self.rotor_drag,
                "tilt_max_deg": self.tilt_max_deg, "max_speed_mps": self.max_speed_mps}


IRIS = Platform()

HUMMINGBIRD = Platform(
    name="AscTec Hummingbird (RotorS model)",
    source="ethz-asl/rotors_simulator rotors_description/urdf/hummingbird.xacro",
    mass_kg=0.68 + 4 * 0.009,
    inertia=(0.007, 0.007, 0.012),
    rotors=((0.17, 0.0, 0.01), (0.0, 0.17, 0.01), (-0.17, 0.0, 0.01), (0.0, -0.17, 0.01)),  # front, left, back, right
    spin=(-1, 1, -1, 1),  # front and back cw, left and right ccw
    motor_constant=8.54858e-6,
    max_rot_velocity=838.0,
    moment_constant=0.016,
    motor_tau_s=0.02,
    rotor_drag=8.06428e-5,
    box=(0.54, 0.54, 0.12),
    tilt_max_deg=70.0,
    max_speed_mps=15.0,
)

#: the platforms ``dreus validate physics --platform`` flies
PLATFORMS = {"iris": IRIS, "hummingbird": HUMMINGBIRD}

_SEVERITY_RGBA = ("0.85 0.75 0.35 1", "0.9 0.5 0.2 1", "0.8 0.2 0.15 1", "0.6 0.6 0.6 1")


def mjcf(layout: Layout, platform: Platform = IRIS, dt: float = 0.002) -> str:
    """The MJCF of a world: ground, one box per building cell (coloured by severity), one mocap box per
    debris cube (moved by ``set_debris``), one free-flying quadrotor per UAV with four filtered thrust
    actuators. Only quadrotors collide with anything (contype 1 vs the obstacles' 2); debris is a hazard volume
    that no quadrotor bounces off (contype 4), its contacts found by overlap."""
    c = layout.cell_m
    X, Y, _ = layout.size
    parts = [f'<mujoco model="dreus-physics"><option timestep="{dt}" gravity="0 0 {-G}"/>',
             '<default><geom contype="0" conaffinity="0"/></default>',
             "<worldbody>",
             f'<geom name="ground" type="plane" pos="{X * c / 2} {Y * c / 2} 0" size="{X * c} {Y * c} 1" '
             'contype="2" conaffinity="0" rgba="0.4 0.5 0.4 1"/>']
    xs, ys = np.nonzero(layout.height_map > 0)
    for x, y in zip(xs, ys, strict=True):
        h = float(layout.height_map[x, y]) * c
        rgba = _SEVERITY_RGBA[int(layout.severity_map[x, y])]
        parts.append(f'<geom name="building_{x}_{y}" type="box" pos="{(x + 0.5) * c} {(y + 0.5) * c} {h / 2}" '
                     f'size="{c / 2} {c / 2} {h / 2}" contype="2" conaffinity="0" rgba="{rgba}"/>')
    debris = layout.centres(layout.debris_cells)
    for i, p in enumerate(debris):
        # contype 4: no quadrotor collides with it physically (see ``MujocoSim._contacts``)
        parts.append(f'<body name="debris{i}" mocap="true" pos="{p[0]} {p[1]} {p[2]}"><geom name="debris{i}" '
                     f'type="box" size="{c / 2} {c / 2} {c / 2}" contype="4" conaffinity="0" rgba="0.5 0.4 0.3 1"/>'
                     "</body>")
    bx, by, bz = (v / 2 for v in platform.box)
    ixx, iyy, izz = platform.inertia
    for i, p in enumerate(layout.centres(layout.uav_cells)):
        parts.append(f'<body name="uav{i}" pos="{p[0]} {p[1]} {p[2]}"><freejoint name="uav{i}"/>'
                     f'<inertial pos="0 0 0" mass="{platform.mass_kg}" diaginertia="{ixx} {iyy} {izz}"/>'
                     f'<geom name="uav{i}" type="box" size="{bx} {by} {bz}" contype="1" conaffinity="3"/>')
        for k, (rx, ry, rz) in enumerate(platform.rotors):
            parts.append(f'<site name="uav{i}_r{k}" pos="{rx} {ry} {rz}"/>')
        parts.append("</body>")
    parts.append("</worldbody><actuator>")
    for i in range(len(layout.uav_cells)):
        for k, s in enumerate(platform.spin):
            parts.append(f'<general site="uav{i}_r{k}" dyntype="filter" dynprm="{platform.motor_tau_s}" '
                         f'gear="0 0 1 0 0 {-s * platform.moment_constant}" ctrllimited="true" '
                         f'ctrlrange="0 {platform.max_thrust}"/>')
    parts.append("</actuator></mujoco>")
    return "\n".join(parts)
