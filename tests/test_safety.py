"""The daemon's own safety checks (layla_daemon.safety)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from layla_planner.cell import default_cell
from layla_planner.laminate import read_course
from layla_planner.planner import plan_course
from layla_planner.trajectory import Trajectory, decode, encode
from layla_daemon.safety import (
    MAX_PER_KIND,
    CommandCheck,
    SafetyFault,
    check_commands,
    validate_trajectory,
)
from layla_planner.transfer import plan_transfer, transfer_limits

CELL = default_cell()
ROBOT = CELL.robot_model()
DT = 0.004
HOME = CELL.home()
DEG = np.pi / 180.0


@pytest.fixture(scope="module")
def traj() -> Trajectory:
    c = read_course("layla_planner/data/laminates/simplePath.txt", 1, 1)
    return plan_course(c, CELL, ROBOT).trajectory


def with_arrays(t: Trajectory, q=None, phase=None, s=None, laser=None, **fields) -> Trajectory:
    """A copy of t with some arrays replaced (bytes re-encoded) and/or fields changed."""
    out = msgspec.structs.replace(
        t,
        q=np.ascontiguousarray(q if q is not None else t.q_array(), "<f8").tobytes(),
        phase=np.ascontiguousarray(phase if phase is not None else t.phase_array(), "u1").tobytes(),
        s=np.ascontiguousarray(s if s is not None else t.s_array(), "<f8").tobytes(),
        laser=np.ascontiguousarray(laser if laser is not None else t.laser_array(), "<f8").tobytes(),
    )
    return msgspec.structs.replace(out, **fields) if fields else out


def problems_about(problems: list[str], *words: str) -> list[str]:
    return [p for p in problems if all(w in p for w in words)]


# --- validate_trajectory --------------------------------------------------------------------


def test_planned_trajectory_validates_clean(traj):
    assert validate_trajectory(traj, ROBOT) == []
    assert validate_trajectory(traj, ROBOT, start=traj.q_array()[0]) == []
    assert validate_trajectory(decode(encode(traj)), ROBOT, start=traj.q_array()[0] + 1e-4) == []


def test_nan_named(traj):
    q = traj.q_array().copy()
    q[123, 2] = np.nan
    p = validate_trajectory(with_arrays(traj, q=q), ROBOT)
    assert problems_about(p, "tick 123 A3", "not finite"), p
    assert any("not checked" in x for x in p)


def test_beyond_position_limit_named(traj):
    q = traj.q_array().copy()
    k = 700
    q[k : k + 5, 1] = ROBOT.upper[1] + 0.01
    p = validate_trajectory(with_arrays(traj, q=q), ROBOT)
    hit = problems_about(p, f"tick {k} A2", "upper limit")
    assert hit, p
    assert f"{np.degrees(ROBOT.upper[1]):.4f}°" in hit[0]
    assert f"{np.degrees(ROBOT.upper[1] + 0.01):.4f}°" in hit[0]


def test_one_degree_step_named(traj):
    q = traj.q_array().copy()
    k, j = 1000, 4
    q[k:, j] += 1.0 * DEG
    p = validate_trajectory(with_arrays(traj, q=q), ROBOT)
    vel = problems_about(p, "velocity")
    assert vel and vel[0].startswith(f"tick {k} A5: velocity")
    # 1° in 4 ms = 250 °/s (plus the course's own motion) against the A5 limit in °/s
    assert f"{np.degrees(ROBOT.vel_max[4]):.4g} °/s" in vel[0]
    assert problems_about(p, f"tick {k} A5", "acceleration", "°/s²")
    assert problems_about(p, "A5", "jerk", "°/s³")
    # the step is reported where it is, not anywhere else
    assert all("A5" in x for x in p if "tick" in x)


def test_small_jerk_excess_caught(traj):
    # a 0.0002° step stays within velocity and acceleration but not jerk at 4 ms
    q = traj.q_array().copy()
    q[900:, 0] += 0.0002 * DEG
    p = validate_trajectory(with_arrays(traj, q=q), ROBOT)
    assert p and all("jerk" in x for x in p), p
    assert problems_about(p, "tick 900 A1", "jerk") or problems_about(p, "tick 899 A1", "jerk")


def test_wrong_dt(traj):
    p = validate_trajectory(with_arrays(traj, dt=0.012), ROBOT)
    assert problems_about(p, "dt = 0.012", "0.004"), p
    p = validate_trajectory(traj, ROBOT, dt=0.012)  # the cell's cycle is another
    assert problems_about(p, "dt"), p


def test_laser_out_of_range(traj):
    laser = traj.laser_array().copy()
    laser[50] = 1.5
    p = validate_trajectory(with_arrays(traj, laser=laser), ROBOT)
    assert p == ["tick 50: laser 1.5 is outside [0, 1]"]


def test_non_monotone_s(traj):
    s = traj.s_array().copy()
    s[400] -= 0.01
    p = validate_trajectory(with_arrays(traj, s=s), ROBOT)
    assert problems_about(p, "tick 400", "arc length", "goes back"), p


def test_phase_code(traj):
    ph = traj.phase_array().copy()
    ph[10] = 7
    p = validate_trajectory(with_arrays(traj, phase=ph), ROBOT)
    assert problems_about(p, "tick 10", "phase code 7"), p


def test_truncated_bytes(traj):
    bad = msgspec.structs.replace(traj, q=traj.q[:-8])
    p = validate_trajectory(bad, ROBOT)
    assert problems_about(p, "q has", f"expected {traj.n * 48}"), p
    bad = msgspec.structs.replace(traj, n=traj.n + 1)
    p = validate_trajectory(bad, ROBOT)
    assert len(problems_about(p, "bytes")) == 4
    assert validate_trajectory(msgspec.structs.replace(traj, n=1), ROBOT)


def test_wrong_start(traj):
    start = traj.q_array()[0].copy()
    start[2] += 0.01  # 0.57°
    p = validate_trajectory(traj, ROBOT, start=start)
    assert len(p) == 1 and p[0].startswith("tick 0 A3: starts at"), p
    assert "0.5730° apart" in p[0]


def test_robot_and_version_mismatch(traj):
    p = validate_trajectory(msgspec.structs.replace(traj, robot="kr6_r900", version=9), ROBOT)
    assert problems_about(p, "kr6_r900") and problems_about(p, "version 9")


def test_message_count_is_bounded(traj):
    q = traj.q_array().copy()
    q[:, 3] = np.nan
    p = validate_trajectory(with_arrays(traj, q=q), ROBOT)
    assert len(problems_about(p, "A4", "not finite")) == MAX_PER_KIND
    assert problems_about(p, f"and {traj.n - MAX_PER_KIND} more")


# --- check_commands -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def block():
    """A 10° A1 transfer from home (commands after the current tick) and its history."""
    q1 = HOME.copy()
    q1[0] += 10 * DEG
    Q = plan_transfer(HOME, q1, transfer_limits(ROBOT, CELL.transfer), DT)
    return Q, np.repeat(HOME[None], 3, axis=0)


def test_transfer_block_passes(block):
    Q, prev = block
    r = check_commands(Q, prev, ROBOT, HOME, np.radians(90.0))
    assert r == CommandCheck(True) and r.first_bad is None
    r.raise_if_bad()


def test_axiscorr_window(block):
    Q, prev = block
    win = 5.0 * DEG
    r = check_commands(Q, prev, ROBOT, HOME, win)
    expected = int(np.flatnonzero(np.abs(Q[:, 0] - HOME[0]) > win)[0])
    assert not r.ok and r.first_bad == expected and r.joint == 0
    assert "A1" in r.message and "AXISCORR" in r.message and "±5.0000°" in r.message
    with pytest.raises(SafetyFault) as e:
        r.raise_if_bad()
    assert e.value.tick == expected


def test_jerk_spike_at_right_index(block):
    Q, prev = block
    Q = Q.copy()
    k = len(Q) // 2  # cruising: velocity and acceleration have room
    Q[k:, 3] += 2e-6  # +0.0001°: 31 rad/s³ of jerk at 4 ms
    r = check_commands(Q, prev, ROBOT, HOME, np.pi / 2)
    assert not r.ok and r.first_bad == k and r.joint == 3
    assert r.message.startswith(f"command {k} A4: jerk") and "°/s³" in r.message


def test_continuation_from_previous_commands(block):
    Q, prev = block
    # history that arrived at HOME moving at 0.25 rad/s: the block (starting from rest) would
    # stop A1 within one tick
    moving = HOME[None] - np.array([[2.0], [1.0], [0.0]]) * np.array([1e-3, 0, 0, 0, 0, 0])
    r = check_commands(Q, moving, ROBOT, HOME, np.pi / 2)
    assert not r.ok and r.first_bad == 0 and ("acceleration" in r.message or "jerk" in r.message)


def test_position_limit_and_nan(block):
    Q, prev = block
    Q = Q.copy()
    Q[40:, 2] = ROBOT.lower[2] - 1e-6
    r = check_commands(Q, prev, ROBOT, HOME, 2 * np.pi)
    assert (
        not r.ok
        and r.first_bad == 40
        and r.message.startswith("command 40 A3")
        and "below the lower limit" in r.message
    )
    Q2 = block[0].copy()
    Q2[7, 5] = np.nan
    r = check_commands(Q2, prev, ROBOT, HOME, np.pi)
    assert not r.ok and r.first_bad == 7 and "not finite" in r.message and "A6" in r.message
    r = check_commands(np.zeros((4, 5)), prev, ROBOT, HOME, np.pi)
    assert not r.ok and "shapes" in r.message
