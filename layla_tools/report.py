"""Accuracy report of executed courses: what the robot did against what was planned.

Input: the daemon's per-course records (:mod:`layla_daemon.records`), one row per robot packet
(``t,ipoc,phase,cmd_a1..cmd_a6,act_a1..act_a6,latency_us``; ``cmd`` the reply to that packet,
``act`` the ``AIPos`` the robot reported in it) plus the JSON summary, and the course re-planned
from its laminate file with the cell it was laid with (the planner is deterministic, so the
re-planned trajectory is the one that was streamed; :func:`plan_index` checks that it is).

What is computed (per course, :func:`analyse_course`; pure functions of arrays, SI units):

* **Time base.** Rows are put on the robot's own clock (IPOC): a packet the robot never sent
  (an IPOC gap) becomes a row whose command is the previous one (the robot holds its last
  correction, HOLDON) and whose actual position is interpolated; such rows are marked and left
  out of the error statistics.
* **Servo delay.** The lag between command and actual, from the normalised cross-correlation of
  the commanded and actual joint positions (summed over the joints), peak refined by a parabola
  through its three highest samples (:func:`estimate_delay`). For a pure delay of N cycles it is
  N cycles; for a delay plus a first-order lag it is the delay plus the time constant (the
  centroid of the servo's impulse response), the lag a constant-speed motion shows — on the
  emulator (one cycle of transport, the reply shows two packets later, plus a 20 ms lag) 26 ms.
* **Executed path.** TCP positions by forward kinematics of the actual joints (as reported,
  0.0001° steps) in the laminate frame, shifted back in time by the servo delay so that row k
  (the command of plan tick k, at arc length s_k) is compared with where the robot was a delay
  later. *Path error*: distance of each deposit point from the fitted course (the tool path's
  centerline sampled every 0.5 mm, :func:`layla_planner.verify.polyline_distance`), a geometric
  figure that does not depend on timing; *tracking error*: distance from the commanded TCP of
  the same tick, after the delay is removed (includes along-track lag); *waypoint deviation*:
  distance of each given waypoint from the executed deposit polyline (includes the fit's own
  smoothing of the waypoints, reported next to it).
* **Laydown speed.** Planned (the time law's ṡ at each tick), commanded (central differences of
  the commanded TCP positions — exact floats), measured (|J(q)·q̇| from the RTS-smoothed Kalman
  estimate of the actual joints, :func:`layla_daemon.estimator.smooth_record` and
  :func:`~layla_daemon.estimator.tcp_speeds`, shifted by the delay). Error max/mean and the
  share of the deposit *length* within ±1 % / ±0.5 % of the planned speed; the same figures
  without the stretches disturbed by RSI events (late replies, lost packets: ``QUIET_WINDOW``
  around each) to separate the motion from the communication.
* **Joints.** Request (the planned trajectory on the robot's clock: plan tick k at cycle k),
  command (what the daemon sent), actual (Kalman); velocity, acceleration, jerk and their peaks
  as % of the limits — request and command by backward differences (what the controller's
  monitors see), actual from the filter (jerk: differences of the filtered acceleration).
* **RSI health.** Reply latency percentiles and histogram, late replies (> one cycle), IPOC
  gaps and lost packets, samples the daemon sent twice because the robot's ``Delay`` said it had
  not taken the reply in time (a repeated plan sample mid-course), the largest ``Delay`` the
  robot reported (from the summary). All of these are *RSI events*.
* **Laser.** The planned power fraction (constant line energy: P ∝ planned speed / requested
  speed), the power the *measured* speed would need for the design line energy
  (v_measured / v_requested), and the energy-per-length error P·v_req / v_measured − 1 at the
  TCP. The laser command travels in the same packet as the joint command and acts at once,
  while the TCP follows a servo delay later: the laser *leads* the tow by delay × speed along
  the course (reported as ``laser_lead``); the last ``laser_lead`` of every course gets no laser
  unless the laser command is delayed by the servo delay. The energy statistics are over the
  rest of the deposit.

I/O sits at the edges: :func:`read_record`, :func:`find_records`, :func:`replan`,
:func:`analyse_record` (reads, re-plans, analyses), :func:`markdown` (text).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from layla_planner.kinematics import fk
from layla_planner.robot import AXES, RobotModel
from layla_planner.timing import tick_usage
from layla_planner.trajectory import DEPOSIT
from layla_planner.transforms import inverse
from layla_planner.verify import polyline_distance

from layla_daemon.estimator import smooth_record, tcp_speeds
from layla_daemon.records import read_course_csv

__all__ = [
    "REFERENCE",
    "RecordData",
    "PlanData",
    "CourseReport",
    "DelayEstimate",
    "read_record",
    "find_records",
    "replan",
    "analyse_course",
    "analyse_record",
    "regularise",
    "plan_index",
    "estimate_delay",
    "shift",
    "tcp_positions",
    "speed_from_positions",
    "error_stats",
    "share_within",
    "latency_stats",
    "ipoc_stats",
    "event_mask",
    "energy_error",
    "reference_comparison",
    "markdown",
    "run_summary",
]

KINDS = ("velocity", "acceleration", "jerk")
#: Published results of the original system on a real KR 210 (the same two sample courses):
#: laminate stem → (description, mean path error m, max laydown speed error m/s).
REFERENCE: dict[str, tuple[str, float, float]] = {
    "circularPath": ("single arc", 0.03e-3, 1.7e-3),
    "simplePath": ("S-course with an inflection point", 0.05e-3, 3.5e-3),
}
#: Spacing of the fitted-course polyline the path error is measured against, m.
CURVE_SPACING = 0.5e-3
#: Ticks before/after an RSI event (late reply, lost packet) treated as disturbed by it
#: (the emulated servo's 20 ms lag has decayed below 0.1 % after ≈ 140 ms).
QUIET_WINDOW = (10, 50)
#: Largest servo delay searched for, s.
MAX_DELAY = 0.25
#: Joint commands equal to a plan sample within this are that sample, rad.
MATCH_TOL = 1e-9
#: Latency histogram bin width, µs.
LATENCY_BIN_US = 100.0


# ------------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------------
@dataclass
class RecordData:
    """One course record as written by the daemon (rows in packet order)."""

    ipoc: np.ndarray  # (n,) int64, ms
    phase: np.ndarray  # (n,) str
    cmd: np.ndarray  # (n, 6) rad
    act: np.ndarray  # (n, 6) rad
    latency_us: np.ndarray  # (n,)
    summary: dict[str, Any] = field(default_factory=dict)
    csv: str = ""
    delay: np.ndarray | None = None  # (n,) the robot's Delay per packet, if recorded


@dataclass
class PlanData:
    """What was planned for a course (from :func:`layla_planner.planner.plan_course`), as arrays."""

    q: np.ndarray  # (m, 6) planned joints per tick, rad
    phase: np.ndarray  # (m,) uint8 (APPROACH/DEPOSIT/RETRACT)
    s: np.ndarray  # (m,) arc length, m, 0 at the deposit start
    sdot: np.ndarray  # (m,) planned TCP speed along the path, m/s
    laser: np.ndarray  # (m,) planned laser power fraction
    length: float  # deposit length, m
    laydown_speed: float  # m/s
    requested_speed: float  # m/s
    curve: np.ndarray  # (K, 3) fitted course (tool path centerline) every CURVE_SPACING, laminate frame
    curve_s: np.ndarray  # (K,) arc length of the curve samples
    waypoints: np.ndarray  # (N, 3) given waypoints in laying order, laminate frame
    waypoint_s: np.ndarray  # (N,) chord parameter of the waypoints along the fit (≈ arc length)
    fit_max_dev: float = 0.0
    fit_mean_dev: float = 0.0
    speed_limited_by: str = ""
    limiting_joint: str = ""
    reversed: bool = False
    dt: float = 0.004

    @classmethod
    def from_result(cls, result, course, reversed: bool = False) -> "PlanData":
        """From a :class:`~layla_planner.planner.PlanResult` of ``course`` (a laminate Course)."""
        traj, path, fit = result.trajectory, result.path, result.fit
        L = float(path.length)
        cs = np.arange(-5e-3, L + 5e-3 + CURVE_SPACING / 2, CURVE_SPACING)
        pts = course.points[::-1] if reversed else course.points
        # chord parameter of every given waypoint (duplicates share the kept neighbour's)
        u = np.interp(np.arange(len(pts)), fit.kept, fit.u) if len(fit.kept) > 1 else np.zeros(len(pts))
        info = traj.info
        return cls(
            q=traj.q_array().copy(),
            phase=traj.phase_array().copy(),
            s=traj.s_array().copy(),
            sdot=np.asarray(result.tick_sdot, float).copy(),
            laser=traj.laser_array().copy(),
            length=L,
            laydown_speed=float(info.laydown_speed),
            requested_speed=float(info.requested_speed),
            curve=path.position(cs),
            curve_s=cs,
            waypoints=np.asarray(pts, float),
            waypoint_s=u,
            fit_max_dev=float(fit.max_dev),
            fit_mean_dev=float(fit.mean_dev),
            speed_limited_by=info.speed_limited_by,
            limiting_joint=info.limiting_joint,
            reversed=reversed,
            dt=float(traj.dt),
        )


def read_record(csv_path: str | Path) -> RecordData:
    """Read a course record CSV (and its JSON summary next to it, if present).

    Columns are found by name; an optional per-row ``delay`` column (the robot's ``Delay``) is
    used when present (late cycles the robot saw but the daemon's latency did not show)."""
    csv_path = Path(csv_path)
    need = (
        "t",
        "ipoc",
        "phase",
        *(f"cmd_a{i}" for i in range(1, 7)),
        *(f"act_a{i}" for i in range(1, 7)),
        "latency_us",
    )
    cols = read_course_csv(csv_path, need)
    if not len(cols["ipoc"]):
        raise ValueError(f"{csv_path}: the record has no rows")
    summary = {}
    js = csv_path.with_suffix(".json")
    if js.exists():
        summary = json.loads(js.read_text())
    cmd = np.column_stack([cols[f"cmd_a{i}"] for i in range(1, 7)])
    act = np.column_stack([cols[f"act_a{i}"] for i in range(1, 7)])
    rec = RecordData(
        ipoc=cols["ipoc"],
        phase=cols["phase"],
        cmd=cmd,
        act=act,
        latency_us=cols["latency_us"],
        summary=summary,
        csv=str(csv_path),
    )
    if "delay" in cols:
        rec.delay = cols["delay"]
    return rec


def find_records(path: str | Path) -> list[Path]:
    """Record CSVs under ``path``: a run directory, a records root with ``run-*`` directories,
    a demo directory, or one record CSV/JSON; sorted by run, then job id."""
    p = Path(path)
    if p.is_file():
        return [p.with_suffix(".csv")]
    if not p.is_dir():
        raise FileNotFoundError(2, "no such run directory", str(p))
    found = sorted(p.rglob("L*_C*_job*.csv"))

    def key(f: Path):
        job = f.stem.rsplit("_job", 1)[-1]
        return (str(f.parent), int(job) if job.isdigit() else 0, f.name)

    return sorted(found, key=key)


def newest_run(records: list[Path]) -> tuple[list[Path], list[Path]]:
    """The records of the newest run among ``records`` (a run: the directory a record is in),
    and the older run directories left out.

    The daemon names its runs ``run-YYYYmmdd-HHMMSS``: newest is the greatest such name; runs
    named otherwise are ordered by their directories' modification time, after the named ones."""
    runs = sorted({f.parent for f in records}, key=_run_order)
    if len(runs) <= 1:
        return list(records), []
    return [f for f in records if f.parent == runs[-1]], runs[:-1]


def _run_order(d: Path) -> tuple:
    import re

    m = re.fullmatch(r"run-(\d{8}-\d{6})(?:[-_.].*)?", d.name)
    try:
        mtime = d.stat().st_mtime
    except OSError:
        mtime = 0.0
    return (1, m.group(1), mtime, str(d)) if m else (0, "", mtime, str(d))


def replan(
    summary: dict[str, Any], cell, robot: RobotModel | None = None, cmd0: np.ndarray | None = None
) -> tuple[PlanData, list[str]]:
    """Re-plan the course a record came from (laminate file named in its summary).

    The record says whether the course was laid reversed; records from before it did are
    re-planned both ways, and with the record's first command ``cmd0`` the direction that
    starts there is kept.
    Returns (plan, warnings).
    """
    from layla_planner.laminate import index_laminate
    from layla_planner.placement import course_as_laid, resolve_stacking
    from layla_planner.planner import PlanOptions, plan_course

    src = summary.get("source", "")
    if not src:
        raise ValueError("the record's summary names no laminate file (source)")
    if not Path(src).exists():
        # a shipped sample recorded on another machine: look it up by name
        from layla_planner import __file__ as _pkg

        cand = Path(_pkg).parent / "data" / "laminates" / Path(src).name
        if cand.exists():
            src = str(cand)
    idx = index_laminate(src)
    stacking = resolve_stacking(idx, cell, "auto")
    course = course_as_laid(idx, int(summary["layer"]), int(summary["course"]), cell, stacking=stacking)
    # on the mold it was laid on (the record says which kind), repaired if it was
    repair = bool(summary.get("repair") or summary.get("repairs"))  # older records: only what was repaired
    mold = None
    if summary.get("normals_source") in ("reconstructed", "mesh"):
        from layla_planner.surface import laminate_mold

        mold = laminate_mold(idx, cell, stacking.mode, mesh=cell.mold.mesh, repair=repair)
    robot = robot or cell.robot_model()
    warnings: list[str] = []
    best: tuple[float, PlanData] | None = None
    known = summary.get("reversed")
    for rev in (bool(known),) if known is not None else (False, True):
        res = plan_course(course, cell, robot, PlanOptions(reverse=rev, repair=repair), mold=mold)
        plan = PlanData.from_result(res, res.course or course, reversed=rev)  # as repaired
        if cmd0 is None:
            return plan, warnings
        d = float(np.abs(plan.q[0] - cmd0).max())
        if best is None or d < best[0]:
            best = (d, plan)
        if d <= MATCH_TOL:
            break
    assert best is not None
    if best[0] > MATCH_TOL:
        warnings.append(
            f"the recorded commands do not start at the re-planned course ({math.degrees(best[0]):.4f}° "
            f"apart): planned with another cell or speed? Arc lengths are then by nearest position"
        )
    planned = summary.get("planned_speed")
    if planned and abs(planned - best[1].laydown_speed) > 1e-9:
        warnings.append(
            f"re-planned laydown speed {best[1].laydown_speed * 1e3:.2f} mm/s differs from the "
            f"recorded {planned * 1e3:.2f} mm/s"
        )
    return best[1], warnings


# ------------------------------------------------------------------------------------------------
# pure building blocks
# ------------------------------------------------------------------------------------------------
@dataclass
class Regular:
    """Record rows on the robot's clock (one row per cycle)."""

    ipoc: np.ndarray
    cmd: np.ndarray
    act: np.ndarray
    latency_us: np.ndarray  # NaN on filled rows
    filled: np.ndarray  # (n,) bool: no packet at this cycle (IPOC gap)
    row: np.ndarray  # (n,) index of the record row (-1 on filled rows)


def regularise(
    ipoc: np.ndarray, cmd: np.ndarray, act: np.ndarray, latency_us: np.ndarray, cycle_ms: int = 4
) -> Regular:
    """Put record rows on a uniform grid of cycles (see the module docstring, *Time base*)."""
    ipoc = np.asarray(ipoc, np.int64)
    k = (ipoc - ipoc[0]) // cycle_ms
    if len(k) > 1 and (np.any(np.diff(k) <= 0) or np.any((ipoc - ipoc[0]) % cycle_ms)):
        raise ValueError("record IPOCs are not increasing multiples of the cycle")
    n = int(k[-1]) + 1
    filled = np.ones(n, bool)
    filled[k] = False
    row = np.full(n, -1, np.int64)
    row[k] = np.arange(len(k))
    last = np.maximum.accumulate(np.where(row >= 0, np.arange(n), 0))  # latest real row at or before
    cmd_g = np.asarray(cmd, float)[row[last]]
    grid = np.arange(n)
    act_g = np.stack([np.interp(grid, k, act[:, j]) for j in range(act.shape[1])], axis=1)
    lat = np.full(n, np.nan)
    lat[k] = latency_us
    return Regular(ipoc[0] + grid * cycle_ms, cmd_g, act_g, lat, filled, row)


def plan_index(cmd: np.ndarray, q_plan: np.ndarray, tol: float = MATCH_TOL) -> np.ndarray:
    """Plan tick (m,) each command row is: the next tick, or the same one again (a hold: the
    stream repeats the last sample at its end, and a lost packet holds the command), else −1
    (a stop segment, a transfer, a different plan)."""
    n, m = len(cmd), len(q_plan)
    idx = np.full(n, -1, np.int64)
    j = 0
    for r in range(n):
        c = cmd[r]
        if j < m and np.abs(c - q_plan[j]).max() <= tol:
            idx[r] = j
            j += 1
        elif j > 0 and np.abs(c - q_plan[j - 1]).max() <= tol:
            idx[r] = j - 1
    return idx


@dataclass
class DelayEstimate:
    delay: float  # s
    ticks: float  # delay / dt
    peak: float  # normalised correlation at the peak (1 = identical shape)
    lags: np.ndarray  # (L,) lag in ticks
    correlation: np.ndarray  # (L,) normalised correlation


def estimate_delay(cmd: np.ndarray, act: np.ndarray, dt: float, max_delay: float = MAX_DELAY) -> DelayEstimate:
    """Delay of ``act`` behind ``cmd`` (both (n, 6) on a uniform grid, rad).

    Normalised cross-correlation of the joint positions (the mean command subtracted, summed
    over joints) with ``act`` advanced by each lag; the robot is at rest before and after a
    record, so both are extended with their end values. The peak is refined by a parabola
    through its three highest samples. Positions, not velocities: for a servo with a lag the
    delay that a constant-speed motion shows (what the path comparison must remove) is the
    centroid of the servo's impulse response, which the broad position correlation finds; the
    correlation of velocities is pulled towards the response's onset by sharp features such as
    a held command after a lost packet.
    """
    qc = np.asarray(cmd, float)
    qa = np.asarray(act, float)
    n = len(qc)
    L = int(round(max_delay / dt))
    mean = qc.mean(axis=0)
    c0 = qc - mean
    pad = np.concatenate((np.repeat(qa[:1], L, axis=0), qa, np.repeat(qa[-1:], L, axis=0))) - mean
    lags = np.arange(-L, L + 1)
    c = np.empty(len(lags))
    e0 = float(np.sum(c0 * c0)) or 1.0
    for i, l in enumerate(lags):
        a = pad[L + l : L + l + n]
        c[i] = np.sum(c0 * a) / (math.sqrt(e0 * float(np.sum(a * a))) or 1.0)
    i = int(np.argmax(c))
    frac = 0.0
    if 0 < i < len(c) - 1:
        y0, y1, y2 = c[i - 1], c[i], c[i + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            frac = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
    ticks = float(lags[i] + frac)
    return DelayEstimate(ticks * dt, ticks, float(c[i]), lags, c)


def shift(x: np.ndarray, ticks: float) -> np.ndarray:
    """``x`` advanced by ``ticks`` rows (fractional: linear interpolation): out[k] = x(k + ticks);
    NaN where that falls outside the data."""
    x = np.asarray(x, float)
    n = len(x)
    src = np.arange(n) + float(ticks)
    i0 = np.floor(src).astype(np.int64)
    f = src - i0
    ok = (i0 >= 0) & ((i0 < n - 1) | ((i0 == n - 1) & (f == 0)))
    i0c = np.clip(i0, 0, max(n - 2, 0))
    f = np.where(i0 == n - 1, 1.0, f) if n > 1 else np.zeros(n)
    if x.ndim > 1:
        f = f.reshape((-1,) + (1,) * (x.ndim - 1))
    out = x[i0c] * (1 - f) + x[np.minimum(i0c + 1, n - 1)] * f
    out[~ok] = np.nan
    return out


def tcp_positions(robot: RobotModel, q: np.ndarray, tcp: np.ndarray, laminate: np.ndarray) -> np.ndarray:
    """TCP positions (n, 3) in the laminate frame (``laminate``: the laminate frame in the base)."""
    return (inverse(laminate) @ fk(robot, np.asarray(q, float)) @ tcp)[:, :3, 3]


def speed_from_positions(p: np.ndarray, dt: float) -> np.ndarray:
    """|dp/dt| (n,) by central differences (one-sided at the ends)."""
    v = np.gradient(np.asarray(p, float), dt, axis=0)
    return np.linalg.norm(v, axis=1)


def error_stats(e: np.ndarray) -> dict[str, float]:
    """max, mean and 95th percentile of non-NaN values (zeros for none)."""
    e = np.asarray(e, float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"max": 0.0, "mean": 0.0, "p95": 0.0}
    return {"max": float(e.max()), "mean": float(e.mean()), "p95": float(np.percentile(e, 95))}


def share_within(rel_err: np.ndarray, tol: float, weights: np.ndarray | None = None) -> float:
    """Weighted share (0..1) of finite samples with |rel_err| ≤ tol (weights: e.g. arc length per tick)."""
    rel_err = np.asarray(rel_err, float)
    w = np.ones_like(rel_err) if weights is None else np.asarray(weights, float)
    ok = np.isfinite(rel_err)
    tot = float(w[ok].sum())
    if tot <= 0:
        return 0.0
    return float(w[ok & (np.abs(np.where(ok, rel_err, 0)) <= tol)].sum() / tot)


def latency_stats(latency_us: np.ndarray, cycle_us: float) -> dict[str, float]:
    """Reply latency percentiles (µs) and the late replies (> one cycle)."""
    x = np.asarray(latency_us, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"p50": 0.0, "p90": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0, "late": 0}
    p = np.percentile(x, [50, 90, 99, 99.9])
    return {
        "p50": float(p[0]),
        "p90": float(p[1]),
        "p99": float(p[2]),
        "p999": float(p[3]),
        "max": float(x.max()),
        "late": int(np.sum(x > cycle_us)),
    }


def ipoc_stats(ipoc: np.ndarray, cycle_ms: int) -> dict[str, int]:
    """IPOC gaps (a packet followed by one more than a cycle later) and the packets lost in them."""
    d: np.ndarray = np.diff(np.asarray(ipoc, np.int64))
    gaps = d > cycle_ms
    lost = int(np.floor_divide(d[gaps], cycle_ms).sum()) - int(gaps.sum())
    return {"gaps": int(gaps.sum()), "lost": lost, "out_of_order": int(np.sum(d <= 0))}


def event_mask(events: np.ndarray, window: tuple[int, int] = QUIET_WINDOW) -> np.ndarray:
    """Rows within (before, after) rows of an event (bool (n,) in, bool (n,) out)."""
    events = np.asarray(events, bool)
    n = len(events)
    out = np.zeros(n, bool)
    for i in np.flatnonzero(events):
        out[max(i - window[0], 0) : min(i + window[1] + 1, n)] = True
    return out


def energy_error(laser: np.ndarray, v_meas: np.ndarray, v_req: float) -> np.ndarray:
    """Relative line-energy error at the TCP: P·v_req / v_measured − 1 (P the power fraction
    of nominal, which lays the design line energy at v_req)."""
    v = np.asarray(v_meas, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(v > 0, np.asarray(laser, float) * v_req / v - 1.0, np.nan)


def _stream_usage(q: np.ndarray, dt: float, robot: RobotModel) -> np.ndarray:
    """Peak share (3, 6) of the velocity/acceleration/jerk limits of sampled positions (backward
    differences, from and to rest as the controller sees them)."""
    if len(q) < 2:
        return np.zeros((3, 6))
    return tick_usage(q, dt, robot.vel_max, robot.acc_max, robot.jerk_max).max(axis=1)


def _backward(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Backward-difference velocity, acceleration, jerk (each (n, 6), zeros before the first)."""
    v = np.zeros_like(q)
    v[1:] = np.diff(q, axis=0) / dt
    a = np.zeros_like(q)
    a[1:] = np.diff(v, axis=0) / dt
    j = np.zeros_like(q)
    j[1:] = np.diff(a, axis=0) / dt
    return v, a, j


# ------------------------------------------------------------------------------------------------
# the analysis of one course
# ------------------------------------------------------------------------------------------------
@dataclass
class CourseReport:
    """Figures (SI units; shares 0..1) and the series behind the plots of one executed course."""

    key: str
    source: str
    layer: int
    course: int
    job_id: int
    outcome: str
    csv: str
    figures: dict[str, Any]
    series: dict[str, np.ndarray] = field(repr=False)
    warnings: list[str] = field(default_factory=list)
    deviations: list[str] = field(default_factory=list)
    """What the daemon's verdict found outside the cell's tolerances (outcome ``deviated``)."""

    @property
    def name(self) -> str:
        return Path(self.source).stem

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("series")
        return d


def analyse_course(
    rec: RecordData,
    plan: PlanData,
    robot: RobotModel,
    tcp: np.ndarray,
    laminate: np.ndarray,
    cycle_ms: int = 4,
    warnings: list[str] | None = None,
) -> CourseReport:
    """Everything the report says about one course (see the module docstring)."""
    warnings = list(warnings or [])
    dt = cycle_ms / 1000.0
    summ = rec.summary
    reg = regularise(rec.ipoc, rec.cmd, rec.act, rec.latency_us, cycle_ms)
    n = len(reg.cmd)
    t = (reg.ipoc - reg.ipoc[0]) / 1000.0

    # --- which plan tick each row commands; request on the robot's clock ----------------------------
    idx = plan_index(reg.cmd, plan.q)
    p_cmd = tcp_positions(robot, reg.cmd, tcp, laminate)
    p_plan = tcp_positions(robot, plan.q, tcp, laminate)
    unmatched = idx < 0
    if unmatched.any():  # stop segment rows (or another plan): the nearest planned position
        d2 = ((p_cmd[unmatched, None, :] - p_plan[None, :, :]) ** 2).sum(axis=2)
        idx_near = np.argmin(d2, axis=1)
    else:
        idx_near = np.zeros(0, np.int64)
    idx_any = idx.copy()
    idx_any[unmatched] = idx_near
    n_unmatched = int((unmatched & ~reg.filled).sum())
    stop_rows = int(np.sum(rec.phase == "stop"))
    if n_unmatched > stop_rows:
        warnings.append(f"{n_unmatched - stop_rows} recorded commands are not samples of the re-planned course")
    first = int(np.argmax(idx == 0)) if np.any(idx == 0) else 0
    tick_of_row = np.clip(np.arange(n) - first, 0, len(plan.q) - 1)
    q_req = plan.q[tick_of_row]
    s_row = plan.s[idx_any]
    v_plan = np.where(unmatched, np.nan, plan.sdot[idx_any])
    laser_row = np.where(unmatched, 0.0, plan.laser[idx_any])
    dep = (idx >= 0) & (plan.phase[idx_any] == DEPOSIT) & ~reg.filled
    # a repeated tick (hold) is the same arc length again: count each deposit tick once
    dep &= np.concatenate(([True], idx[1:] != idx[:-1]))

    # --- servo delay ----------------------------------------------------------------------------------
    de = estimate_delay(reg.cmd, reg.act, dt)
    D = de.ticks

    # --- Kalman estimate of the actual joints ---------------------------------------------------------
    if n >= 8:
        q_s, qd_s, qdd_s = smooth_record(reg.act, dt, robot)
    else:
        q_s, qd_s, qdd_s = reg.act.copy(), np.zeros_like(reg.act), np.zeros_like(reg.act)
    qddd_s = np.gradient(qdd_s, dt, axis=0) if n >= 2 else np.zeros_like(qdd_s)

    # --- executed path -------------------------------------------------------------------------------
    p_act = tcp_positions(robot, reg.act, tcp, laminate)
    p_al = shift(p_act, D)
    filled_al = shift(reg.filled.astype(float), D) > 0
    ok = dep & np.all(np.isfinite(p_al), axis=1) & ~filled_al
    path_err = np.full(n, np.nan)
    track_err = np.full(n, np.nan)
    cmd_path_err = np.full(n, np.nan)
    if ok.any():
        path_err[ok] = polyline_distance(p_al[ok], plan.curve)
        track_err[ok] = np.linalg.norm(p_al[ok] - p_cmd[ok], axis=1)
        cmd_path_err[ok] = polyline_distance(p_cmd[ok], plan.curve)
    lag_err = np.linalg.norm(p_act - p_cmd, axis=1)
    # waypoints against the executed deposit (one row either side: the deposit ends between ticks)
    rows_dep = np.flatnonzero(ok)
    wp_err = np.zeros(0)
    wp_s = np.zeros(0)
    if rows_dep.size >= 2:
        lo, hi = max(rows_dep[0] - 1, 0), min(rows_dep[-1] + 2, n)
        poly = p_al[lo:hi]
        poly = poly[np.all(np.isfinite(poly), axis=1)]
        s_reached = float(np.nanmax(s_row[ok]))
        sel = plan.waypoint_s <= s_reached + 1e-4
        wp_err = polyline_distance(plan.waypoints[sel], poly)
        wp_s = plan.waypoint_s[sel]

    # --- laydown speed ----------------------------------------------------------------------------------
    v_cmd = speed_from_positions(p_cmd, dt)
    v_meas = shift(tcp_speeds(robot, q_s, qd_s, tcp), D)
    with np.errstate(invalid="ignore"):
        speed_err = np.where(ok, v_meas - v_plan, np.nan)
        rel = speed_err / v_plan
    ds = np.where(ok, np.nan_to_num(v_plan) * dt, 0.0)  # deposit length per tick
    late_rows = np.nan_to_num(reg.latency_us, nan=0.0) > cycle_ms * 1000.0
    # a plan sample sent twice mid-course: the robot's Delay said it had not taken our reply in
    # time (it held instead), so the daemon sent that sample again
    resent = (idx >= 0) & ~reg.filled & np.concatenate(([False], idx[1:] == idx[:-1])) & (idx < len(plan.q) - 1)
    events = late_rows | reg.filled | resent
    if rec.delay is not None:
        d_g = np.zeros(n, bool)
        real = reg.row >= 0
        d_g[real] = rec.delay[reg.row[real]] > 0
        events |= d_g
    # an event at cycle r disturbs the actual from r on; aligned row k looks at the actual at k + D
    disturbed = shift(event_mask(events).astype(float), D)
    disturbed = np.nan_to_num(disturbed, nan=0.0) > 0
    quiet = ok & ~disturbed
    se = error_stats(np.abs(speed_err))
    sq = error_stats(np.abs(np.where(quiet, speed_err, np.nan)))

    # --- joints ---------------------------------------------------------------------------------------
    vr, ar, jr = _backward(q_req, dt)
    vc, ac, jc = _backward(reg.cmd, dt)
    calm = ~event_mask(events)  # rows (in time) not disturbed by an RSI event

    def peaks(rows: np.ndarray, *xs: np.ndarray) -> np.ndarray:
        if not rows.any():
            return np.zeros((3, 6))
        return np.stack(
            [np.abs(x[rows]).max(axis=0) / lim for x, lim in zip(xs, (robot.vel_max, robot.acc_max, robot.jerk_max))]
        )

    usage = {
        "request": _stream_usage(plan.q, dt, robot),
        "command": _stream_usage(reg.cmd, dt, robot),
        "actual": peaks(np.ones(n, bool), qd_s, qdd_s, qddd_s),
    }
    usage_quiet = {
        "request": usage["request"],
        "command": peaks(calm, vc, ac, jc),
        "actual": peaks(calm, qd_s, qdd_s, qddd_s),
    }
    # the highest measured usage of velocity or acceleration (the filtered jerk of 0.0001° steps
    # is noise-dominated: reported, not ranked)
    ua = usage_quiet["actual"][:2]
    kj = np.unravel_index(int(np.argmax(ua)), ua.shape)

    # --- RSI ----------------------------------------------------------------------------------------------
    ls = latency_stats(rec.latency_us, cycle_ms * 1000.0)
    gs = ipoc_stats(rec.ipoc, cycle_ms)

    # --- laser ------------------------------------------------------------------------------------------
    v_req = plan.requested_speed
    laser_at_tcp = shift(laser_row, D)  # the power when the TCP is where row k commanded it
    e_err = np.where(ok, energy_error(laser_at_tcp, v_meas, v_req), np.nan)
    lead = D * dt * plan.laydown_speed
    interior = (
        ok
        & (s_row <= plan.length - max(lead, 0.0) - 2 * dt * plan.laydown_speed)
        & (s_row >= -min(lead, 0.0) + 2 * dt * plan.laydown_speed)
    )
    ee = error_stats(np.abs(np.where(interior, e_err, np.nan)))

    ps, ts, cs = error_stats(path_err), error_stats(track_err), error_stats(cmd_path_err)
    dep_len = float(ds.sum())  # the weight of the shares: planned length per deposit tick
    figs: dict[str, Any] = {
        "ticks": int(len(rec.ipoc)),
        "duration": float(t[-1]) if n else 0.0,
        "deposit_ticks": int(ok.sum()),
        "planned_length": plan.length,
        "deposit_length": float(np.ptp(s_row[ok])) if ok.sum() > 1 else 0.0,
        "reversed": plan.reversed,
        "delay": de.delay,
        "delay_ticks": de.ticks,
        "delay_correlation": de.peak,
        "path_error_max": ps["max"],
        "path_error_mean": ps["mean"],
        "path_error_p95": ps["p95"],
        "command_path_error_max": cs["max"],
        "command_path_error_mean": cs["mean"],
        "tracking_error_max": ts["max"],
        "tracking_error_mean": ts["mean"],
        "tracking_error_p95": ts["p95"],
        "lag_error_max": float(lag_err[dep].max()) if dep.any() else 0.0,
        "waypoint_error_max": float(wp_err.max()) if wp_err.size else 0.0,
        "waypoint_error_mean": float(wp_err.mean()) if wp_err.size else 0.0,
        "waypoints": int(wp_err.size),
        "fit_error_max": plan.fit_max_dev,
        "fit_error_mean": plan.fit_mean_dev,
        "requested_speed": v_req,
        "planned_speed": plan.laydown_speed,
        "commanded_speed_mean": float(np.mean(v_cmd[ok])) if ok.any() else 0.0,
        "measured_speed_mean": float(np.nanmean(v_meas[ok])) if ok.any() else 0.0,
        "measured_speed_min": float(np.nanmin(v_meas[ok])) if ok.any() else 0.0,
        "measured_speed_max": float(np.nanmax(v_meas[ok])) if ok.any() else 0.0,
        "speed_error_max": se["max"],
        "speed_error_mean": se["mean"],
        "speed_error_p95": se["p95"],
        "speed_error_bias": float(np.nanmean(speed_err[ok])) if ok.any() else 0.0,
        "speed_within_1pct": share_within(np.where(ok, rel, np.nan), 0.01, ds),
        "speed_within_05pct": share_within(np.where(ok, rel, np.nan), 0.005, ds),
        "quiet_share": float(ds[quiet].sum() / dep_len) if dep_len > 0 else 0.0,
        "rsi_events": int(events.sum()),
        "speed_error_max_quiet": sq["max"],
        "speed_error_mean_quiet": sq["mean"],
        "speed_within_1pct_quiet": share_within(np.where(quiet, rel, np.nan), 0.01, ds),
        "speed_within_05pct_quiet": share_within(np.where(quiet, rel, np.nan), 0.005, ds),
        "peak_pct": {src: {k: (100 * u[i]).tolist() for i, k in enumerate(KINDS)} for src, u in usage.items()},
        "peak_pct_quiet": {
            src: {k: (100 * u[i]).tolist() for i, k in enumerate(KINDS)} for src, u in usage_quiet.items()
        },
        "speed_limited_by": plan.speed_limited_by,
        "limiting_joint_plan": plan.limiting_joint,
        "limiting_joint_actual": f"{AXES[kj[1]]} {KINDS[kj[0]]}",
        "limiting_usage_actual": float(100 * ua[kj]),
        "latency_p50_us": ls["p50"],
        "latency_p90_us": ls["p90"],
        "latency_p99_us": ls["p99"],
        "latency_p999_us": ls["p999"],
        "latency_max_us": ls["max"],
        "late_replies": ls["late"],
        "ipoc_gaps": gs["gaps"],
        "lost_packets": gs["lost"],
        "max_delay": int(summ.get("max_delay", 0)),
        "resent_samples": int(resent.sum()),
        "laser_lead": lead,
        "energy_error_max": ee["max"],
        "energy_error_mean": ee["mean"],
        "energy_within_1pct": share_within(np.where(interior, e_err, np.nan), 0.01, ds),
    }
    series = {
        "t": t,
        "s": s_row,
        "deposit": ok,
        "quiet": quiet,
        "filled": reg.filled,
        "events": events,
        "path_error": path_err,
        "tracking_error": track_err,
        "command_path_error": cmd_path_err,
        "lag_error": lag_err,
        "v_plan": v_plan,
        "v_cmd": v_cmd,
        "v_meas": v_meas,
        "speed_error": speed_err,
        "laser": laser_at_tcp,
        "laser_plan": laser_row,
        "laser_implied": np.where(ok, v_meas / v_req, np.nan),
        "energy_error": e_err,
        "p_cmd": p_cmd,
        "p_act": p_act,
        "p_aligned": p_al,
        "curve": plan.curve,
        "curve_s": plan.curve_s,
        "waypoints": plan.waypoints,
        "waypoint_error": wp_err,
        "waypoint_s": wp_s,
        "q_req": q_req,
        "q_cmd": reg.cmd,
        "q_act": q_s,
        "q_act_aligned": shift(reg.act, D),
        "qd_req": vr,
        "qd_cmd": vc,
        "qd_act": qd_s,
        "qdd_req": ar,
        "qdd_cmd": ac,
        "qdd_act": qdd_s,
        "qddd_req": jr,
        "qddd_cmd": jc,
        "qddd_act": qddd_s,
        "vel_max": robot.vel_max,
        "acc_max": robot.acc_max,
        "jerk_max": robot.jerk_max,
        "latency_us": np.asarray(rec.latency_us, float),
        "cycle_us": np.array(cycle_ms * 1000.0),
        "delay_lags": de.lags * dt,
        "delay_correlation": de.correlation,
    }
    layer = int(summ.get("layer", 0))
    course = int(summ.get("course", 0))
    job = int(summ.get("job_id", 0))
    source = str(summ.get("source", ""))
    stem = Path(source).stem if source else "course"
    return CourseReport(
        key=f"{stem}_L{layer}_C{course}_job{job}",
        source=source,
        layer=layer,
        course=course,
        job_id=job,
        outcome=str(summ.get("outcome", "")),
        csv=rec.csv,
        figures=figs,
        series=series,
        warnings=warnings,
        deviations=[str(d) for d in summ.get("deviations", [])],
    )


def analyse_record(csv_path: str | Path, cell, robot: RobotModel | None = None) -> CourseReport:
    """Read one record, re-plan its course with ``cell`` and analyse it."""
    rec = read_record(csv_path)
    if not rec.summary:
        raise ValueError(f"{csv_path}: no JSON summary next to the record (it names the course)")
    robot = robot or cell.robot_model()
    plan, warnings = replan(rec.summary, cell, robot, cmd0=rec.cmd[0])
    return analyse_course(rec, plan, robot, cell.tcp_matrix(), cell.laminate_matrix(), cell.rsi.cycle_ms, warnings)


# ------------------------------------------------------------------------------------------------
# run level, reference comparison, markdown
# ------------------------------------------------------------------------------------------------
def run_summary(reports: list[CourseReport], cycle_ms: int = 4) -> dict[str, Any]:
    """Figures over all courses of a report."""
    if not reports:
        return {}
    lat = np.concatenate([r.series["latency_us"] for r in reports])
    ls = latency_stats(lat, cycle_ms * 1000.0)
    f = [r.figures for r in reports]
    length = sum(x["deposit_length"] for x in f)
    return {
        "courses": len(reports),
        "deposit_length": length,
        "path_error_max": max(x["path_error_max"] for x in f),
        "path_error_mean": (sum(x["path_error_mean"] * x["deposit_length"] for x in f) / length) if length else 0.0,
        "speed_error_max": max(x["speed_error_max"] for x in f),
        "speed_within_1pct": (sum(x["speed_within_1pct"] * x["deposit_length"] for x in f) / length) if length else 0.0,
        "delay_min": min(x["delay"] for x in f),
        "delay_max": max(x["delay"] for x in f),
        "late_replies": sum(x["late_replies"] for x in f),
        "ipoc_gaps": sum(x["ipoc_gaps"] for x in f),
        "resent_samples": sum(x["resent_samples"] for x in f),
        "lost_packets": sum(x["lost_packets"] for x in f),
        "max_delay": max(x["max_delay"] for x in f),
        **{f"latency_{k}_us": v for k, v in ls.items() if k != "late"},
    }


def reference_comparison(reports: list[CourseReport]) -> list[dict[str, Any]]:
    """Rows comparing the reference courses in ``reports`` with the published real-robot results."""
    rows = []
    for r in reports:
        ref = REFERENCE.get(r.name)
        if ref is None:
            continue
        f = r.figures
        rows.append(
            {
                "course": r.name,
                "description": ref[0],
                "key": r.key,
                "published_path_error_mean": ref[1],
                "path_error_mean": f["path_error_mean"],
                "path_error_max": f["path_error_max"],
                "published_speed_error_max": ref[2],
                "speed_error_max": f["speed_error_max"],
                "speed_error_max_quiet": f["speed_error_max_quiet"],
                "late_replies": f["late_replies"],
                "resent_samples": f["resent_samples"],
                "lost_packets": f["lost_packets"],
            }
        )
    return rows


def _mm(x: float, nd: int = 3) -> str:
    return f"{x * 1e3:.{nd}f}"


def _pct(x: float, nd: int = 1) -> str:
    return f"{x * 100:.{nd}f} %"


def markdown(
    reports: list[CourseReport],
    images: dict[str, dict[str, str]] | None = None,
    run_images: dict[str, str] | None = None,
    title: str = "LayLa accuracy report",
    context: str = "",
) -> str:
    """The text of ``report.md``: run summary, reference comparison, one section per course
    (``images``: per course key, figure kind → file name relative to the report)."""
    images = images or {}
    out = [f"# {title}", ""]
    if context:
        out += [context, ""]
    rs = run_summary(reports)
    if rs:
        out += [
            "## Summary",
            "",
            "| course | outcome | delay ms | path err mean / p95 / max mm | tracking err max mm | "
            "planned mm/s | measured mm/s | speed err max mm/s | within ±1 % | within ±0.5 % | "
            "late / resent / lost | limited by |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
        ]
        for r in reports:
            f = r.figures
            out.append(
                f"| {r.name} L{r.layer} C{r.course} #{r.job_id} | {r.outcome} | {f['delay'] * 1e3:.1f} | "
                f"{_mm(f['path_error_mean'], 4)} / {_mm(f['path_error_p95'], 4)} / {_mm(f['path_error_max'], 4)} | "
                f"{_mm(f['tracking_error_max'])} | "
                f"{f['planned_speed'] * 1e3:.2f} | {f['measured_speed_mean'] * 1e3:.2f} | "
                f"{f['speed_error_max'] * 1e3:.2f} | {_pct(f['speed_within_1pct'])} | "
                f"{_pct(f['speed_within_05pct'])} | {f['late_replies']} / {f['resent_samples']} / {f['lost_packets']} | "
                f"{f['speed_limited_by'] or 'not limited'} |"
            )
        out += [
            "",
            f"{rs['courses']} course(s), {rs['deposit_length'] * 1e3:.0f} mm deposited; path error "
            f"mean {_mm(rs['path_error_mean'], 4)} mm, max {_mm(rs['path_error_max'], 4)} mm; servo delay "
            f"{rs['delay_min'] * 1e3:.1f}–{rs['delay_max'] * 1e3:.1f} ms; reply latency p50 "
            f"{rs['latency_p50_us']:.0f} µs, p99 {rs['latency_p99_us']:.0f} µs, max "
            f"{rs['latency_max_us']:.0f} µs; {rs['late_replies']} late replies, {rs['resent_samples']} samples resent "
            f"(late for the robot), {rs['ipoc_gaps']} IPOC "
            f"gaps ({rs['lost_packets']} packets lost), largest Delay {rs['max_delay']}.",
            "",
        ]
        if run_images:
            out += [
                "| " + " | ".join(run_images) + " |",
                "|" + "---|" * len(run_images),
                "| " + " | ".join(f"![{k}]({v})" for k, v in run_images.items()) + " |",
                "",
            ]
    ref = reference_comparison(reports)
    if ref:
        out += [
            "## Against the published real-robot results",
            "",
            "The original system on a real KR 210 against LayLa on the RSI emulator (planner → daemon → "
            "emulated KR C4 with one cycle of delay, a 20 ms first-order servo lag and 0.0001° feedback). "
            "The emulator has no arm dynamics: the figures measure what planning, streaming and the "
            "servo model contribute, not a real arm's dynamics.",
            "",
            "| course | published mean path error mm | measured mean mm | measured max mm | "
            "published max speed error mm/s | measured max mm/s | without RSI events mm/s | late / resent / lost |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for x in ref:
            out.append(
                f"| {x['course']} ({x['description']}) | {_mm(x['published_path_error_mean'], 2)} | "
                f"{_mm(x['path_error_mean'], 4)} | {_mm(x['path_error_max'], 4)} | "
                f"{x['published_speed_error_max'] * 1e3:.1f} | {x['speed_error_max'] * 1e3:.2f} | "
                f"{x['speed_error_max_quiet'] * 1e3:.2f} | {x['late_replies']} / {x['resent_samples']} / "
                f"{x['lost_packets']} |"
            )
        out.append("")
    for r in reports:
        out += _course_section(r, images.get(r.key, {}))
    return "\n".join(out) + "\n"


def _course_section(r: CourseReport, imgs: dict[str, str]) -> list[str]:
    f = r.figures
    out = [
        f"## {r.name} layer {r.layer} course {r.course} (job {r.job_id}, {r.outcome})",
        "",
        f"Record `{r.csv}`; {f['ticks']} packets, {f['duration']:.2f} s; deposit "
        f"{f['deposit_length'] * 1e3:.1f} of {f['planned_length'] * 1e3:.1f} mm"
        + (" (laid reversed)" if f["reversed"] else "")
        + ".",
        "",
    ]
    for d in r.deviations:
        out += [f"> **deviation (daemon's verdict):** {d}", ""]
    for w in r.warnings:
        out += [f"> **warning:** {w}", ""]
    out += [
        "### Path",
        "",
        f"Servo delay estimated from the data: **{f['delay'] * 1e3:.1f} ms** ({f['delay_ticks']:.2f} cycles, "
        f"1 − correlation {1 - f['delay_correlation']:.1e}); removed before comparing.",
        "",
        "| error on the deposit | max mm | mean mm | p95 mm |",
        "|---|---:|---:|---:|",
        f"| executed path vs fitted course | {_mm(f['path_error_max'], 4)} | {_mm(f['path_error_mean'], 4)} | "
        f"{_mm(f['path_error_p95'], 4)} |",
        f"| executed vs commanded TCP, delay removed | {_mm(f['tracking_error_max'], 4)} | "
        f"{_mm(f['tracking_error_mean'], 4)} | {_mm(f['tracking_error_p95'], 4)} |",
        f"| commanded path vs fitted course (planner) | {_mm(f['command_path_error_max'], 4)} | "
        f"{_mm(f['command_path_error_mean'], 4)} | |",
        f"| waypoints vs executed path ({f['waypoints']} waypoints) | {_mm(f['waypoint_error_max'], 4)} | "
        f"{_mm(f['waypoint_error_mean'], 4)} | |",
        f"| waypoints vs fitted course (smoothing) | {_mm(f['fit_error_max'], 4)} | {_mm(f['fit_error_mean'], 4)} | |",
        f"| executed vs commanded TCP, delay not removed | {_mm(f['lag_error_max'], 3)} | | |",
        "",
    ]
    out += [
        "### Laydown speed",
        "",
        "| | mm/s |",
        "|---|---:|",
        f"| requested | {f['requested_speed'] * 1e3:.2f} |",
        f"| planned | {f['planned_speed'] * 1e3:.2f} |",
        f"| commanded (mean) | {f['commanded_speed_mean'] * 1e3:.3f} |",
        f"| measured (Kalman, mean / min / max) | {f['measured_speed_mean'] * 1e3:.3f} / "
        f"{f['measured_speed_min'] * 1e3:.3f} / {f['measured_speed_max'] * 1e3:.3f} |",
        f"| error max / mean / bias | {f['speed_error_max'] * 1e3:.3f} / {f['speed_error_mean'] * 1e3:.3f} / "
        f"{f['speed_error_bias'] * 1e3:+.3f} |",
        f"| error max / mean without RSI events ({_pct(f['quiet_share'])} of the deposit) | "
        f"{f['speed_error_max_quiet'] * 1e3:.3f} / {f['speed_error_mean_quiet'] * 1e3:.3f} |",
        "",
        f"Deposit length within ±1 %: **{_pct(f['speed_within_1pct'])}**, within ±0.5 %: "
        f"**{_pct(f['speed_within_05pct'])}** (without RSI events: {_pct(f['speed_within_1pct_quiet'])} / "
        f"{_pct(f['speed_within_05pct_quiet'])}).",
        "",
    ]
    pk, pq = f["peak_pct"], f["peak_pct_quiet"]
    out += [
        "### Joints",
        "",
        f"Speed limited by: {f['speed_limited_by'] or 'nothing (requested speed reached)'}; highest planned "
        f"usage {f['limiting_joint_plan']}; highest measured usage {f['limiting_joint_actual']} "
        f"({f['limiting_usage_actual']:.1f} %). Request: the planned trajectory; command: what the daemon "
        f"sent; actual: the Kalman-smoothed feedback (its jerk is the difference of filtered accelerations of "
        f"0.0001° steps, noise-dominated). Command and actual outside the stretches disturbed by RSI events.",
        "",
        "| peak % of limit | " + " | ".join(AXES) + " |",
        "|---|" + "---:|" * 6,
    ]
    for src in ("request", "command", "actual"):
        for k in KINDS:
            out.append(f"| {src} {k} | " + " | ".join(f"{x:.1f}" for x in pq[src][k]) + " |")
    worse = [
        (src, k, j, pk[src][k][j])
        for src in ("command", "actual")
        for k in KINDS
        for j in range(6)
        if pk[src][k][j] > pq[src][k][j] + 0.05
    ]
    if worse:
        src, k, j, v = max(worse, key=lambda x: x[3])
        out += [
            "",
            f"With the RSI events included the {src} reaches {v:.0f} % of the {AXES[j]} {k} limit "
            f"(a held command after a lost or late packet is a step in velocity).",
        ]
    out += [
        "",
        "### RSI",
        "",
        "| p50 µs | p90 µs | p99 µs | p99.9 µs | max µs | late replies | samples resent (robot Delay) | "
        "IPOC gaps | lost packets | max Delay |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {f['latency_p50_us']:.0f} | {f['latency_p90_us']:.0f} | {f['latency_p99_us']:.0f} | "
        f"{f['latency_p999_us']:.0f} | {f['latency_max_us']:.0f} | {f['late_replies']} | {f['resent_samples']} | "
        f"{f['ipoc_gaps']} | {f['lost_packets']} | {f['max_delay']} |",
        "",
        "### Laser",
        "",
        f"Energy per length at the TCP (planned power against the power the measured speed needs): error max "
        f"{_pct(f['energy_error_max'], 2)}, mean {_pct(f['energy_error_mean'], 3)}, within ±1 % on "
        f"{_pct(f['energy_within_1pct'])} of the deposit. The laser command leads the TCP by "
        f"{f['laser_lead'] * 1e3:.2f} mm (servo delay × speed): the last {f['laser_lead'] * 1e3:.2f} mm of the "
        f"course get no laser unless the laser is delayed by the servo delay.",
        "",
    ]
    if imgs:
        names = list(imgs)
        for i in range(0, len(names), 2):
            pair = names[i : i + 2]
            out += [
                "| " + " | ".join(k.replace("_", " ") for k in pair) + " |",
                "|" + "---|" * len(pair),
                "| " + " | ".join(f"![{k}]({imgs[k]})" for k in pair) + " |",
                "",
            ]
    return out
