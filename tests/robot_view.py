"""What the robot received: the emulator's tick log as the oracle of the end-to-end tests.

The daemon's own records say what it *meant* to send; these helpers read what the emulated
controller *took* (its ``--log`` CSV: IPOC, commanded and actual axes in degrees, Delay, the
late flag), so a test judges the daemon by the robot's view. Limits are checked with the
independent finite-difference oracle (:mod:`oracle`), excluding only the cycles the robot
itself held (no on-time reply: ``late``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oracle import FdUsage, fd_usage

#: The emulator logs axes in degrees with 6 decimals: a ±0.5e-6° rounding per sample, i.e. at
#: most this much of a finite difference of order 1, 2, 3 at 4 ms (rad/s, rad/s², rad/s³).
DT = 0.004
QUANT = np.radians(0.5e-6)
FD_QUANT = (2 * QUANT / DT, 4 * QUANT / DT**2, 8 * QUANT / DT**3)


@dataclass
class RobotLog:
    ipoc: np.ndarray
    cmd: np.ndarray
    """(n, 6) the commanded axes the robot applied at each tick, rad."""
    act: np.ndarray
    delay: np.ndarray
    late: np.ndarray
    """(n,) True where the robot held: no on-time reply to the previous packet."""
    sent: np.ndarray
    """(n,) True where the robot sent a packet at that tick."""
    dt: float = DT
    """The RSI cycle, s (the IPOC step)."""

    def _limits(self, robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The robot's limits widened by the log's rounding at this cycle."""
        q = (2 * QUANT / self.dt, 4 * QUANT / self.dt**2, 8 * QUANT / self.dt**3)
        return robot.vel_max + q[0], robot.acc_max + q[1], robot.jerk_max + q[2]

    @property
    def taken(self) -> np.ndarray:
        """The commands in the order the robot took them (held cycles left out), rad."""
        return self.cmd[~self.late]

    def usage(self, robot, rows: slice | np.ndarray = slice(None)) -> FdUsage:
        """Peak velocity, acceleration and jerk of the applied commands over ``rows`` (held cycles
        excluded), against the robot's limits widened by the log's rounding."""
        return fd_usage(self.cmd[rows], self.dt, *self._limits(robot), ignore=self.late[rows])

    def held_runs(self) -> np.ndarray:
        """(n,) True on the cycles of runs of two or more held cycles in a row: there the robot
        stood still, and what follows is a start from that rest."""
        late = self.late
        return late & (np.roll(late, 1) | np.roll(late, -1))

    def usage_from_rests(self, robot) -> list[tuple[int, int, FdUsage]]:
        """Usage of the applied commands *including* the multi-cycle holds: the log cut at each
        run of held cycles — up to the run (its entry is the network's doing), and from the
        run's last three rows (at rest) on, so a restart must start from that rest. Isolated
        single held cycles (a resend covers them) are left out. [(first row, end row, usage)]."""
        late, runs = self.late, self.held_runs()
        lim = self._limits(robot)
        idx = np.flatnonzero(runs)
        if not len(idx):
            return [(0, len(late), fd_usage(self.cmd, self.dt, *lim, ignore=late))]
        starts = idx[np.r_[True, np.diff(idx) > 1]]
        ends = idx[np.r_[np.diff(idx) > 1, True]]
        pieces = (
            [(0, starts[0])]
            + [(max(e - 2, 0), s) for e, s in zip(ends[:-1], starts[1:])]
            + [(max(ends[-1] - 2, 0), len(late))]
        )
        return [(a, b, fd_usage(self.cmd[a:b], self.dt, *lim, ignore=late[a:b] & ~runs[a:b])) for a, b in pieces]


def robot_log(emu) -> RobotLog:
    """Read the emulator's tick log (stop the emulator first: it flushes on exit)."""
    rows = emu.rows()
    assert rows, f"no emulator log in {emu.log_csv}"
    cmd = np.radians([[float(r[f"cmd_A{k}"]) for k in range(1, 7)] for r in rows])
    act = np.radians([[float(r[f"act_A{k}"]) for k in range(1, 7)] for r in rows])
    ipoc = np.array([int(r["ipoc"]) for r in rows])
    step = int(np.median(np.diff(ipoc))) if len(ipoc) > 1 else 4
    return RobotLog(
        ipoc=ipoc,
        dt=step / 1000.0,
        cmd=cmd,
        act=act,
        delay=np.array([int(r["delay"]) for r in rows]),
        late=np.array([r["late"] == "1" for r in rows]),
        sent=np.array([r["sent"] == "1" for r in rows]),
    )


def find_block(taken: np.ndarray, block: np.ndarray, tol: float = 4 * QUANT) -> int:
    """Index in ``taken`` where ``block`` (m, 6) appears sample for sample (within the log's
    rounding); the last such place. AssertionError if it never does."""
    m = len(block)
    cand = np.flatnonzero(np.abs(taken[: len(taken) - m + 1] - block[0]).max(axis=1) <= tol)
    for o in cand[::-1]:
        if np.abs(taken[o : o + m] - block).max() <= tol:
            return int(o)
    best = min((np.abs(taken[o : o + m] - block).max() for o in cand), default=np.inf)
    raise AssertionError(
        f"the block of {m} samples never reached the robot sample for sample "
        f"({len(cand)} candidate starts, closest {np.degrees(best):.3g}°)"
    )


def times_taken(taken: np.ndarray, block: np.ndarray, tol: float = 4 * QUANT) -> int:
    """How often ``block`` (m, 6) appears in ``taken`` sample for sample (the robot laid it)."""
    m = len(block)
    cand = np.flatnonzero(np.abs(taken[: len(taken) - m + 1] - block[0]).max(axis=1) <= tol)
    return sum(1 for o in cand if np.abs(taken[o : o + m] - block).max() <= tol)


def demo_laid_once(emu, items, daemon_log: str) -> dict[int, int]:
    """What the robot took (the emulator ``emu``'s tick log; stop it first), judged for the demo
    laminate's courses ``items`` ((job id, layer, course)) laid by the reference cell: no limit
    broken; each started once by the daemon and found exactly once, sample for sample, among
    the commands the robot took (unless the daemon rejoined it after a hold: then not sample for
    sample, and left out). Returns {job id: row of the robot's log where the course starts}."""
    import re

    from layla_planner.cell import default_cell
    from layla_planner.laminate import index_laminate
    from layla_planner.placement import course_as_laid, resolve_stacking
    from layla_planner.planner import plan_course
    from layla_tools.localcell import DEMO

    cell = default_cell()
    robot = cell.robot_model()
    idx = index_laminate(DEMO)
    assert resolve_stacking(idx, cell, "auto").mode == "ply"
    log = robot_log(emu)
    assert log.usage(robot).within()
    starts = {}
    for i, layer, course in items:
        assert len(re.findall(rf"course-started job {i}:", daemon_log)) == 1, i
        if f"rejoined job {i}:" in daemon_log:
            continue
        plan = plan_course(course_as_laid(idx, layer, course, cell), cell, robot).trajectory
        assert times_taken(log.taken, plan.q_array()) == 1, (i, layer, course)
        starts[i] = find_block(log.taken, plan.q_array())
    return starts
