"""The seam between the validator and a rigid-body simulator.

The validator only ever calls the five operations of :class:`Simulator`: reset to a world's layout,
set the debris, command one waypoint per UAV, advance the clock (flying the waypoints), and read
poses (plus render). A backend owns its quadrotor model and controller, as CoppeliaSim's quadcopter
owns its own, so a CoppeliaSim backend would implement this Protocol over its remote API where
CoppeliaSim runs; the MuJoCo backend (``mujoco_sim``) is the one shipped, because it is the one a
test can run here.

Frames: metres, x / y along the grid's axes, z up from the ground. Grid cube (i, j, k) spans
[i, i + 1) x [j, j + 1) cells horizontally and [k - 1, k) cells of height (level 0 is the ground
layer, where survivors walk; UAVs fly at k >= 1), so its centre is ((i + .5) c, (j + .5) c, (k - .5) c).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Layout:
    """A grid world's static scene and initial positions, in the grid's own cells."""

    cell_m: float
    size: tuple[int, int, int]
    height_map: np.ndarray  # (X, Y) building height in levels, 0 where none
    severity_map: np.ndarray  # (X, Y) 0 minor, 1 moderate, 2 severe, 3 where none
    uav_cells: np.ndarray  # (A, 3)
    debris_cells: np.ndarray  # (D, 3)

    def centres(self, cells: np.ndarray) -> np.ndarray:
        """(N, 3) cube centres in metres of (N, 3) grid cells."""
        return cube_centres(cells, self.cell_m)


def cube_centres(cells: np.ndarray, cell_m: float) -> np.ndarray:
    """Centres in metres of grid cubes (see the module docstring for the frame)."""
    return (np.asarray(cells, dtype=float) + np.array([0.5, 0.5, -0.5])) * cell_m


def cubes_of(pos_m: np.ndarray, cell_m: float) -> np.ndarray:
    """The grid cube each (N, 3) position in metres lies in (may be outside the grid)."""
    return (np.floor(np.asarray(pos_m) / cell_m) + np.array([0, 0, 1])).astype(np.intp)


@dataclass
class StepLog:
    """What one ``advance`` measured, per UAV (A) and per control tick (T)."""

    arrival_s: np.ndarray  # (A,) first time within arrive_m of the waypoint; inf if never in the step
    end_error_m: np.ndarray  # (A,) distance to the waypoint at the end of the step
    tracking_m: np.ndarray  # (T, A) distance of the true position to the reference, every tick
    thrust_ns: np.ndarray  # (A,) integral of the summed rotor thrusts over the step, N s
    contacts: dict = field(default_factory=dict)  # kind -> (A,) contact onsets (collisions) in the step
    trail: np.ndarray | None = None  # (F, A, 3) positions at the frames kept for an animation
    upsets: np.ndarray | None = None  # (A,) onsets of a loss of control in the step: turned over or hit the ground


class Simulator(Protocol):
    """A rigid-body simulator flying one quadrotor per UAV (the validator's only view of it)."""

    def reset(self, layout: Layout, seed: int) -> None:
        """Build the scene of ``layout`` with the UAVs at rest at their cubes' centres; seed the wind and GPS."""

    def set_debris(self, cells: np.ndarray, duration_s: float) -> None:
        """Move the debris to these (D, 3) cubes, linearly over the next ``duration_s`` of sim time."""

    def command(self, waypoints_m: np.ndarray, end_velocity: np.ndarray, via_m: np.ndarray | None = None) -> None:
        """Fly each UAV to its (A, 3) waypoint over the next step, passing it with ``end_velocity``, through its
        (A, 3) ``via_m`` point halfway where that is not NaN (a diagonal past an obstacle's corner)."""

    def advance(self, duration_s: float, keep_frames: int = 0) -> StepLog:
        """Simulate ``duration_s`` seconds (flying the commanded waypoints) and say what happened."""

    def poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True (A, 3) positions in m, (A, 4) quaternions (w, x, y, z) and (A, 3) velocities in m/s."""

    def render(self) -> np.ndarray:
        """An RGB image (H, W, 3) of the scene now."""
