"""Independent checks of a planned trajectory against its course (forward kinematics only).

Nothing here uses the planner's intermediate products: the joint samples are run through
forward kinematics and compared with the waypoints as given. Used by the tests, by `layla plan`
to report what a trajectory really does, and by reports.
"""

from __future__ import annotations

import msgspec
import numpy as np

from .cell import CellConfig
from .coverage import polyline_closest
from .kinematics import fk
from .laminate import Course
from .robot import RobotModel
from .timing import tick_usage
from .trajectory import DEPOSIT, Trajectory
from .transforms import inverse


class Verification(msgspec.Struct, kw_only=True):
    """Measured quality of a trajectory (SI units; shares in 0..1)."""

    laydown_speed: float
    """Median TCP speed on the deposit ticks, m/s."""
    speed_within_05pct: float
    """Share of deposit ticks whose TCP speed is within ±0.5 % of ``laydown_speed``."""
    speed_max_error: float
    """Largest |speed − laydown_speed| on the deposit ticks, m/s."""
    path_max_dev: float
    """Largest distance of a given waypoint from the executed deposit path (the polyline of the
    TCP positions at the 4 ms ticks, ≤ 0.4 mm apart at 0.1 m/s), m."""
    path_mean_dev: float
    polyline_max_dev: float
    """Largest distance of a deposit TCP position from the waypoint polyline, m (includes the
    chord error of sparse waypoints on curved courses)."""
    tool_x_max_angle: float
    """Largest angle between tool x and −(direction of travel) on the deposit, rad."""
    limit_usage: list[float]
    """Peak share of each limit [position, velocity, acceleration, jerk], max over joints and
    ticks; position as the distance from the middle of the range over the half range (1 = at a
    limit); the others by finite differences at dt, from rest before and to rest after."""
    laser_matches_deposit: bool
    """Laser on (> 0) exactly on the deposit ticks."""
    deposit_ticks: int


def tcp_frames_laminate(traj: Trajectory, robot: RobotModel, cell: CellConfig) -> np.ndarray:
    """TCP frames (n, 4, 4) of every tick in the laminate frame (m), by forward kinematics."""
    T = inverse(cell.laminate_matrix()) @ fk(robot, traj.q_array()) @ cell.tcp_matrix()
    return T


def polyline_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance (n,) of points p (n, 3) from the polyline through poly (m, 3), vectorised."""
    return polyline_closest(p, poly)[0]


def verify(traj: Trajectory, course: Course, cell: CellConfig, robot: RobotModel | None = None) -> Verification:
    """Measure a trajectory of ``course`` by forward kinematics of its joint samples."""
    robot = robot or cell.robot_model()
    T = tcp_frames_laminate(traj, robot, cell)
    p = T[:, :3, 3]
    dt = traj.dt
    phase = traj.phase_array()
    dep = phase == DEPOSIT
    # central-difference TCP velocity at every interior tick
    vel = np.zeros_like(p)
    vel[1:-1] = (p[2:] - p[:-2]) / (2 * dt)
    speed = np.linalg.norm(vel, axis=1)
    dep_int = dep.copy()
    dep_int[[0, -1]] = False
    sp = speed[dep_int]
    v = float(np.median(sp)) if sp.size else 0.0
    within = float(np.mean(np.abs(sp - v) <= 0.005 * v)) if sp.size else 0.0
    pts = course.points[::-1] if traj.reversed else course.points
    # the executed deposit: its ticks plus one on either side (the deposit ends between ticks)
    idx = np.flatnonzero(dep)
    around = slice(max(idx[0] - 1, 0), idx[-1] + 2) if idx.size else slice(0, 0)
    dev = polyline_distance(pts, p[around]) if idx.size >= 2 else np.full(1, np.inf)
    dev_poly = polyline_distance(p[dep], pts) if dep.any() else np.full(1, np.inf)
    travel = vel[dep_int] / np.maximum(np.linalg.norm(vel[dep_int], axis=1, keepdims=True), 1e-12)
    xax = T[dep_int, :3, 0]
    ang = np.arccos(np.clip(np.sum(-xax * travel, axis=1), -1.0, 1.0)) if sp.size else np.zeros(1)
    q = traj.q_array()
    usage = tick_usage(q, dt, robot.vel_max, robot.acc_max, robot.jerk_max).max(axis=(1, 2))
    centre = 0.5 * (robot.upper + robot.lower)
    half = 0.5 * (robot.upper - robot.lower)
    pos_usage = float(np.max(np.abs(q - centre) / half))
    laser = traj.laser_array()
    return Verification(
        laydown_speed=v,
        speed_within_05pct=within,
        speed_max_error=float(np.max(np.abs(sp - v))) if sp.size else 0.0,
        path_max_dev=float(dev.max()),
        path_mean_dev=float(dev.mean()),
        polyline_max_dev=float(dev_poly.max()),
        tool_x_max_angle=float(ang.max()),
        limit_usage=[pos_usage, *map(float, usage)],
        laser_matches_deposit=bool(np.array_equal(laser > 0.0, dep)),
        deposit_ticks=int(dep.sum()),
    )
