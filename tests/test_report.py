"""`layla report` (layla_tools.report, report_plots, cli.report_cmd).

Synthetic records are built from a planned course the way the daemon records one: ``cmd`` the
planned joints, one row per robot packet, ``act`` what a robot with a known defect reports —
the command delayed by N cycles, a lateral path offset (exact IK of offset TCP poses), a speed
dip (a time warp of the plan), lost packets and a late-reply burst — quantised to 0.0001° and
written with the daemon's own :func:`layla_daemon.records.write_course_record`. The report must
recover each defect within the tolerance stated in the test. The last tests lay a real layer on
the RSI emulator (``layla demo``, planner → daemon → emulator over UDP) and assert the report's
figures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cli.main import main as layla
from layla_tools import report as rp
from layla_daemon.records import write_course_record
from layla_planner.cell import default_cell, load_cell
from layla_planner.kinematics import branch_of, fk, ik_branch
from layla_planner.laminate import read_course
from layla_planner.planner import plan_course
from layla_planner.trajectory import DEPOSIT
from layla_planner.transforms import inverse

ROOT = Path(__file__).resolve().parents[1]
LAMINATES = ROOT / "layla_planner" / "data" / "laminates"
DT = 0.004
STEP = np.radians(1e-4)  # RSI feedback resolution


# ------------------------------------------------------------------------------------------------
# synthetic records
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cell():
    return default_cell()


@pytest.fixture(scope="module")
def robot(cell):
    return cell.robot_model()


@pytest.fixture(scope="module")
def planned(cell, robot):
    """circularPath (the single-arc reference course) planned with the reference cell."""
    course = read_course(LAMINATES / "circularPath.txt", 1, 1)
    return course, plan_course(course, cell, robot)


def quantise(q: np.ndarray) -> np.ndarray:
    return np.radians(np.round(np.degrees(q), 4))


def delayed(q: np.ndarray, n: int) -> np.ndarray:
    """q delayed by n cycles (the robot at rest at q[0] before)."""
    return np.concatenate((np.repeat(q[:1], n, axis=0), q[: len(q) - n])) if n else q.copy()


def write_record(
    directory: Path,
    course,
    res,
    cmd: np.ndarray,
    act: np.ndarray,
    robot,
    cell,
    *,
    ipoc: np.ndarray | None = None,
    latency_us: np.ndarray | None = None,
    delay: np.ndarray | None = None,
    job_id: int = 1,
    tail: int = 8,
    index: np.ndarray | None = None,
) -> Path:
    """A record as the daemon writes it (plus ``tail`` packets holding the last command, as the
    stream does at the end of a course); ``index``: the plan sample of each command row (default
    0, 1, 2 …). Returns the CSV path."""
    traj = res.trajectory
    n = len(cmd)
    idx = np.minimum(np.arange(n), traj.n - 1) if index is None else np.asarray(index)
    cmd = np.concatenate((cmd, np.repeat(cmd[-1:], tail, axis=0)))
    act = np.concatenate((act, np.repeat(act[-1:], tail, axis=0)))
    phase = np.concatenate((traj.phase_array()[idx], np.full(tail, traj.phase_array()[idx[-1]])))
    s = np.concatenate((traj.s_array()[idx], np.full(tail, traj.s_array()[idx[-1]])))
    m = n + tail
    if ipoc is None:
        ipoc = 1_000_000 + 4 * np.arange(m)
    else:
        ipoc = np.concatenate((ipoc, ipoc[-1] + 4 * np.arange(1, tail + 1)))
    lat = np.full(m, 150.0) if latency_us is None else np.concatenate((latency_us, np.full(tail, 150.0)))
    dly = np.zeros(m, np.int32) if delay is None else np.concatenate((delay, np.zeros(tail, np.int32)))
    rows = {
        "ipoc": np.asarray(ipoc, np.int64),
        "cmd": cmd,
        "act": quantise(act),
        "phase": phase.astype(np.uint8),
        "seg": np.ones(m, np.int64),
        "idx": np.concatenate((idx, np.full(tail, idx[-1]))),
        "s": s,
        "lat": (lat * 1000).astype(np.int64),
        "delay": dly,
    }
    summ = write_course_record(
        directory,
        rows,
        job_id=job_id,
        source=course.source,
        layer=course.layer,
        course=course.course,
        outcome="done",
        reason="",
        started=0.0,
        finished=1.0,
        planned_speed=traj.info.laydown_speed,
        robot=robot,
        tcp=cell.tcp_matrix(),
    )
    return Path(summ.csv)


def offset_joints(res, robot, cell, offset: float) -> np.ndarray:
    """Joints that put the TCP ``offset`` (m) to the left of the course in the mold plane — full
    on the deposit, blended in on the approach and out on the retract — by exact IK."""
    traj = res.trajectory
    q = traj.q_array()
    s = traj.s_array()
    tcp = cell.tcp_matrix()
    lam = cell.laminate_matrix()
    T = fk(robot, q) @ tcp  # TCP in base
    tan = res.path.position(s, 1)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    left = np.cross([0.0, 0.0, 1.0], tan)
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    L = res.path.length
    ramp = np.clip((s + 0.030) / 0.020, 0, 1) * np.clip((L + 0.030 - s) / 0.020, 0, 1)
    ramp = ramp * ramp * (3 - 2 * ramp)  # smoothstep
    d_base = (lam[:3, :3] @ (offset * ramp[:, None] * left).T).T
    T[:, :3, 3] += d_base
    q_new, ok = ik_branch(robot, T @ inverse(tcp), int(branch_of(robot, q[0])))
    assert ok.all()
    q_new = q_new + 2 * np.pi * np.round((q - q_new) / (2 * np.pi))
    # the IK reproduces the offset poses
    assert np.abs((fk(robot, q_new) @ tcp)[:, :3, 3] - T[:, :3, 3]).max() < 1e-9
    return q_new


def warped(q: np.ndarray, t_c: float, width: float, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The plan followed on a slowed clock: dτ/dt = 1 − depth·b(t), b a raised cosine of
    ``width`` s centred at ``t_c``. Returns (joints at every tick, the speed factor 1 − depth·b)."""
    n = len(q)
    t = np.arange(n) * DT
    x = np.clip((t - (t_c - width / 2)) / width, 0, 1)
    b = 0.5 * (1 - np.cos(2 * np.pi * x))
    factor = 1 - depth * b
    tau = np.concatenate(([0.0], np.cumsum(0.5 * (factor[1:] + factor[:-1]) * DT)))
    k = tau / DT
    return np.stack([np.interp(k, np.arange(n), q[:, j]) for j in range(6)], axis=1), factor


def analyse(csv: Path, cell, robot) -> rp.CourseReport:
    return rp.analyse_record(csv, cell, robot)


# ------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ticks", [0.0, 2.0, 4.5, 7.25])
def test_estimate_delay_recovers_pure_delays(planned, ticks):
    q = planned[1].trajectory.q_array()
    act = rp.shift(q, -ticks)
    act[: int(np.ceil(ticks)) + 1] = q[0]
    de = rp.estimate_delay(q, quantise(act), DT)
    assert de.ticks == pytest.approx(ticks, abs=0.05)
    assert de.delay == pytest.approx(ticks * DT, abs=0.2e-3)


def test_estimate_delay_of_a_first_order_lag_is_its_centroid(planned):
    """One cycle of transport delay plus a discrete first-order lag (the emulated servo): the
    delay a constant-speed motion shows is 1 + (1 − α)/α cycles."""
    q = planned[1].trajectory.q_array()
    alpha = 1 - np.exp(-DT / 0.02)
    y = np.empty_like(q)
    y[0] = q[0]
    for k in range(1, len(q)):
        y[k] = y[k - 1] + alpha * (q[k - 1] - y[k - 1])
    de = rp.estimate_delay(q, quantise(delayed(y, 1)), DT)
    assert de.ticks == pytest.approx(2 + (1 - alpha) / alpha, abs=0.1)


def test_shift_regularise_and_plan_index():
    x = np.arange(10.0)
    assert np.allclose(rp.shift(x, 1.5)[:8], x[:8] + 1.5)
    assert np.isnan(rp.shift(x, 1.5)[8:]).all() and np.isnan(rp.shift(x, -1)[0])
    ipoc = np.array([0, 4, 8, 20, 24])  # two packets lost after 8
    cmd = np.arange(5.0)[:, None] * np.ones(6)
    act = cmd + 0.5
    reg = rp.regularise(ipoc, cmd, act, np.full(5, 100.0))
    assert len(reg.cmd) == 7 and reg.filled.tolist() == [False, False, False, True, True, False, False]
    assert reg.cmd[:, 0].tolist() == [0, 1, 2, 2, 2, 3, 4]  # the robot holds the last command
    assert reg.act[3, 0] == pytest.approx(2.5 + 1 / 3)  # interpolated feedback
    assert np.isnan(reg.latency_us[3])
    plan = np.arange(4.0)[:, None] * np.ones(6)
    idx = rp.plan_index(np.array([0, 1, 1, 2, 3, 3, 9.0])[:, None] * np.ones(6), plan)
    assert idx.tolist() == [0, 1, 1, 2, 3, 3, -1]
    with pytest.raises(ValueError):
        rp.regularise(np.array([0, 8, 4]), cmd[:3], act[:3], np.zeros(3))


def test_shares_stats_and_energy():
    e = np.array([0.0, 0.004, 0.009, 0.02, np.nan])
    assert rp.share_within(e, 0.01) == pytest.approx(0.75)
    assert rp.share_within(e, 0.005, np.array([1, 1, 2, 4, 1.0])) == pytest.approx(2 / 8)
    st = rp.error_stats(np.array([1.0, 2.0, 3.0, np.nan]))
    assert st["max"] == 3 and st["mean"] == 2
    assert rp.energy_error(np.array([1.0, 1.0]), np.array([0.1, 0.095]), 0.1) == pytest.approx([0, 0.1 / 0.095 - 1])
    assert rp.latency_stats(np.array([100, 200, 5000.0]), 4000)["late"] == 1
    assert rp.ipoc_stats(np.array([0, 4, 8, 20, 24]), 4) == {"gaps": 1, "lost": 2, "out_of_order": 0}
    assert rp.event_mask(np.array([0, 0, 0, 1, 0, 0, 0, 0], bool), (1, 2)).tolist() == [
        False,
        False,
        True,
        True,
        True,
        True,
        False,
        False,
    ]


# ------------------------------------------------------------------------------------------------
# injected errors
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [3, 7])
def test_recovers_a_servo_delay(tmp_path, planned, cell, robot, n):
    course, res = planned
    q = res.trajectory.q_array()
    r = analyse(write_record(tmp_path, course, res, q, delayed(q, n), robot, cell), cell, robot)
    f = r.figures
    assert not r.warnings
    assert f["delay"] == pytest.approx(n * DT, abs=0.25e-3)  # ±0.25 ms
    assert f["path_error_mean"] < 2e-6 and f["path_error_max"] < 6e-6  # quantisation only
    assert f["tracking_error_max"] < 6e-6  # the delay is removed
    assert f["lag_error_max"] > 0.9 * n * DT * res.trajectory.info.laydown_speed  # … and was there
    assert f["command_path_error_max"] < 1e-6
    assert f["speed_within_05pct"] == 1.0 and f["speed_error_max"] < 0.3e-3  # Kalman on 0.0001° steps
    assert f["deposit_length"] == pytest.approx(res.path.length, abs=1e-3)
    assert f["late_replies"] == 0 and f["ipoc_gaps"] == 0
    assert f["energy_error_max"] < 2e-3
    # the laser leads the TCP by delay × speed
    assert f["laser_lead"] == pytest.approx(n * DT * res.trajectory.info.laydown_speed, rel=0.05)
    # the fit's own deviation is what the waypoints show
    assert f["waypoint_error_mean"] == pytest.approx(f["fit_error_mean"], abs=5e-6)


def test_recovers_a_path_offset(tmp_path, planned, cell, robot):
    course, res = planned
    q = res.trajectory.q_array()
    off = 0.2e-3
    act = delayed(offset_joints(res, robot, cell, off), 4)
    r = analyse(write_record(tmp_path, course, res, q, act, robot, cell), cell, robot)
    f = r.figures
    assert f["delay"] == pytest.approx(4 * DT, abs=0.5e-3)
    # 0.2 mm off the course everywhere on the deposit: recovered within 5 µm
    assert f["path_error_mean"] == pytest.approx(off, abs=5e-6)
    assert f["path_error_p95"] == pytest.approx(off, abs=5e-6)
    assert f["path_error_max"] == pytest.approx(off, abs=8e-6)
    # tracking = |aligned actual − command|: the offset plus the along-track part of the delay
    # estimate's error (the correlation is pulled a little by the offset ramps: 3.89 ticks for 4)
    along = res.trajectory.info.laydown_speed * abs(f["delay"] - 4 * DT)
    assert f["tracking_error_mean"] == pytest.approx(np.hypot(off, along), abs=5e-6)
    assert f["command_path_error_max"] < 1e-6  # the commands were on course
    assert f["waypoint_error_mean"] == pytest.approx(off, abs=f["fit_error_max"] + 5e-6)
    pe = r.series["path_error"][r.series["deposit"]]
    assert np.nanmin(pe) > off - 8e-6
    # a 0.2 mm offset on a ≥ 0.2 m radius changes the speed by < 0.1 %
    assert f["speed_within_1pct"] == 1.0


def test_recovers_a_speed_dip(tmp_path, planned, cell, robot):
    course, res = planned
    traj = res.trajectory
    q = traj.q_array()
    v = traj.info.laydown_speed
    dep = np.flatnonzero(traj.phase_array() == DEPOSIT)
    t_c = dep[len(dep) // 2] * DT
    depth, width = 0.05, 0.4
    q_w, factor = warped(q, t_c, width, depth)
    r = analyse(write_record(tmp_path, course, res, q, delayed(q_w, 2), robot, cell), cell, robot)
    f = r.figures
    # a 5 % dip: −5 mm/s at 100 mm/s, recovered within 0.3 mm/s
    assert f["speed_error_max"] == pytest.approx(depth * v, abs=0.3e-3)
    assert f["measured_speed_min"] == pytest.approx((1 - depth) * v, abs=0.3e-3)
    assert f["measured_speed_max"] < v * 1.002
    # where: the dip is centred where the plan was at t_c (within 10 mm; the delay estimate
    # absorbs part of the ½·depth·width = 10 ms the robot falls behind)
    s = r.series["s"]
    err = np.where(r.series["deposit"], r.series["speed_error"], np.nan)
    s_min = s[int(np.nanargmin(err))]
    s_c = np.interp(t_c, np.arange(len(q)) * DT, traj.s_array())
    assert abs(s_min - s_c) < 0.010
    # the share outside ±1 %: the length over which 1 − factor > 1 %, to 1 % of the deposit
    out_len = np.sum(((1 - factor) > 0.01) * factor * v * DT)
    L = res.path.length
    assert f["speed_within_1pct"] == pytest.approx(1 - out_len / L, abs=0.01)
    assert f["speed_within_05pct"] < f["speed_within_1pct"]
    # line energy: the laser planned for v gives 1/(1 − depth) − 1 ≈ 5.3 % too much at the dip
    assert f["energy_error_max"] == pytest.approx(1 / (1 - depth) - 1, abs=0.005)
    # the path itself is unaffected
    assert f["path_error_max"] < 10e-6


def test_recovers_lost_packets_and_a_late_burst(tmp_path, planned, cell, robot):
    course, res = planned
    q = res.trajectory.q_array()
    n = len(q)
    # robot clock: three packets lost after packet g (the robot holds the command meanwhile)
    g, lost = n // 3, 3
    eff = np.concatenate((q[: g + 1], np.repeat(q[g : g + 1], lost, axis=0), q[g + 1 :]))
    act_clock = delayed(eff, 2)
    keep = np.ones(len(eff), bool)
    keep[g + 1 : g + 1 + lost] = False
    act = act_clock[keep]
    ipoc = 2_000_000 + 4 * np.flatnonzero(keep)
    rng = np.random.default_rng(3)
    lat = 120 + 40 * rng.random(n)
    b0, burst = 2 * n // 3, 20
    lat[b0 : b0 + burst] = np.linspace(4500, 9000, burst)
    delay = np.zeros(n, np.int32)
    delay[b0 : b0 + burst] = np.arange(1, burst + 1) % 6
    r = analyse(
        write_record(tmp_path, course, res, q, act, robot, cell, ipoc=ipoc, latency_us=lat, delay=delay), cell, robot
    )
    f = r.figures
    assert f["ipoc_gaps"] == 1 and f["lost_packets"] == lost
    assert f["late_replies"] == burst
    assert f["latency_max_us"] == pytest.approx(9000, abs=1)
    assert f["latency_p50_us"] == pytest.approx(140, abs=10)
    assert f["latency_p99_us"] > 4500  # 20 of ~1270 packets: above the 99th percentile
    assert f["max_delay"] == 5
    # on the robot's clock the record is a plain 2-cycle delay: the lost packets are bridged
    assert f["delay"] == pytest.approx(2 * DT, abs=0.25e-3)
    assert f["path_error_max"] < 6e-6 and f["tracking_error_max"] < 8e-6
    # the held command is a real speed dip at the gap, flagged as an RSI event
    assert f["speed_error_max"] > 0.01
    assert f["speed_error_max_quiet"] < 0.5e-3
    assert 0.5 < f["quiet_share"] < 0.98 and f["speed_within_1pct_quiet"] == 1.0
    # the late replies only hurt the daemon's figures (the synthetic robot took every command)
    assert r.series["events"].sum() == lost + burst


def test_recovers_a_late_cycle_from_the_resent_sample(tmp_path, planned, cell, robot):
    """The robot's Delay said our reply to packet g came late: it held its command for that cycle
    and the daemon sent the sample again — the record shows the sample twice, nothing else."""
    course, res = planned
    q = res.trajectory.q_array()
    g = len(q) // 2
    cmd = np.concatenate((q[: g + 1], q[g:]))  # sample g sent twice
    eff = np.concatenate((q[:g], q[g - 1 : g], q[g:]))  # the robot applied g − 1 twice
    index = np.concatenate((np.arange(g + 1), np.arange(g, len(q))))
    r = analyse(write_record(tmp_path, course, res, cmd, delayed(eff, 2), robot, cell, index=index), cell, robot)
    f = r.figures
    assert f["resent_samples"] == 1 and f["late_replies"] == 0 and not r.warnings
    assert f["speed_error_max"] > 0.01  # one held cycle: a deep, short dip
    assert f["speed_error_max_quiet"] < 0.5e-3 and f["quiet_share"] > 0.9
    assert f["path_error_max"] < 6e-6


def test_interrupted_course(tmp_path, planned, cell, robot):
    """An abort mid-deposit: the course's ticks up to k, then the daemon's path-consistent stop
    (phase 'stop', not samples of the plan)."""
    from layla_planner.transfer import path_stop_bounds, plan_path_stop

    course, res = planned
    traj = res.trajectory
    q, s = traj.q_array(), traj.s_array()
    dep = np.flatnonzero(traj.phase_array() == DEPOSIT)
    k = int(dep[len(dep) // 2])
    acc, jerk = path_stop_bounds(q, s, robot, DT)
    q_stop, s_stop = plan_path_stop(q, s, k, DT, acc, jerk)
    cmd = np.concatenate((q[: k + 1], q_stop))
    n = len(cmd)
    rows = {
        "ipoc": 1_000_000 + 4 * np.arange(n),
        "cmd": cmd,
        "act": quantise(delayed(cmd, 3)),
        "phase": np.concatenate((traj.phase_array()[: k + 1], np.full(len(q_stop), 4))).astype(np.uint8),
        "seg": np.ones(n, np.int64),
        "idx": np.arange(n),
        "s": np.concatenate((s[: k + 1], s_stop)),
        "lat": np.full(n, 150_000, np.int64),
        "delay": np.zeros(n, np.int32),
    }
    summ = write_course_record(
        tmp_path,
        rows,
        job_id=4,
        source=course.source,
        layer=1,
        course=1,
        outcome="interrupted",
        reason="aborted by the operator",
        started=0.0,
        finished=1.0,
        planned_speed=traj.info.laydown_speed,
        robot=robot,
        tcp=cell.tcp_matrix(),
        interrupted_at_s=float(s_stop[-1]),
    )
    r = analyse(Path(summ.csv), cell, robot)
    f = r.figures
    assert r.outcome == "interrupted" and not r.warnings
    assert f["delay"] == pytest.approx(3 * DT, abs=0.3e-3)
    # the deposit is reported up to where the course stopped being the plan (the stop is not)
    assert f["deposit_length"] == pytest.approx(s[k], abs=1e-3)
    assert f["path_error_max"] < 6e-6 and f["speed_within_1pct"] == 1.0
    assert 0 < f["waypoints"] < len(course.points)
    # the stop rows get arc lengths by position, past the interruption
    stop = r.series["s"][k + 1 : n]
    assert np.all(np.diff(stop) >= -1e-3) and stop[-1] == pytest.approx(s_stop[-1], abs=1e-3)


def test_reference_comparison_and_markdown(tmp_path, planned, cell, robot):
    course, res = planned
    q = res.trajectory.q_array()
    r = analyse(write_record(tmp_path, course, res, q, delayed(q, 5), robot, cell), cell, robot)
    rows = rp.reference_comparison([r])
    assert len(rows) == 1 and rows[0]["course"] == "circularPath"
    assert rows[0]["published_path_error_mean"] == pytest.approx(0.03e-3)
    assert rows[0]["published_speed_error_max"] == pytest.approx(1.7e-3)
    md = rp.markdown([r], {r.key: {"top_view": "x.png"}})
    assert "## Against the published real-robot results" in md
    assert "| circularPath (single arc) | 0.03 |" in md
    assert "| top view |" in md and "![top_view](x.png)" in md
    assert "Servo delay estimated from the data: **20.0 ms**" in md
    json.dumps(r.to_dict())  # figures are plain JSON


def test_reversed_course_is_found(tmp_path, cell, robot):
    from layla_planner.planner import PlanOptions

    course = read_course(LAMINATES / "circularPath.txt", 1, 1)
    res = plan_course(course, cell, robot, PlanOptions(reverse=True))
    q = res.trajectory.q_array()
    r = analyse(write_record(tmp_path, course, res, q, delayed(q, 3), robot, cell), cell, robot)
    assert r.figures["reversed"] and not r.warnings
    assert r.figures["path_error_max"] < 6e-6


def test_cli_on_synthetic_records(tmp_path, planned, cell, robot, capsys):
    course, res = planned
    q = res.trajectory.q_array()
    run = tmp_path / "records" / "run-20250101-000000"
    write_record(run, course, res, q, delayed(q, 5), robot, cell, job_id=1)
    write_record(run, course, res, q, delayed(offset_joints(res, robot, cell, 0.1e-3), 5), robot, cell, job_id=2)
    out = tmp_path / "rep"
    assert layla(["report", str(tmp_path / "records"), "--out", str(out), "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert "circularPath L1 C1 #1" in text and "circularPath L1 C1 #2" in text
    assert "against the published real-robot results" in text
    data = json.loads((out / "report.json").read_text())
    assert [c["job_id"] for c in data["courses"]] == [1, 2]
    assert data["courses"][1]["figures"]["path_error_mean"] == pytest.approx(0.1e-3, abs=5e-6)
    assert (out / "report.md").read_text().count("## circularPath layer 1 course 1") == 2
    # --course selects; unknown course and empty input are usage errors
    assert layla(["report", str(run), "--layer", "1", "--course", "1", "--out", str(out), "--no-plots"]) == 0
    assert layla(["report", str(run), "--layer", "2", "--course", "1", "--out", str(out), "--no-plots"]) == 2
    assert "no record of layer 2 course 1" in capsys.readouterr().err
    # the old LAYER:COURSE form: a usage error that says what to write instead
    assert layla(["report", str(run), "--course", "1:1", "--out", str(out), "--no-plots"]) == 2
    assert "(a LAYER:COURSE pair? say --layer 1 --course 1)" in capsys.readouterr().err
    assert layla(["report", str(tmp_path / "rep"), "--out", str(out)]) == 2
    assert layla(["report", "--out", str(out)]) == 2
    assert "nothing to report" in capsys.readouterr().err


def test_cli_reports_the_newest_run_unless_all(tmp_path, planned, cell, robot, capsys):
    """A records directory with two runs (a demo directory after two demos): the newest only,
    saying what it left out; --all reports both, the same job of each run told apart."""
    course, res = planned
    q = res.trajectory.q_array()
    old = tmp_path / "records" / "run-20250101-000000"
    new = tmp_path / "records" / "run-20250102-093000"
    for job in (1, 2):
        write_record(old, course, res, q, delayed(q, 5), robot, cell, job_id=job)
    write_record(new, course, res, q, delayed(offset_joints(res, robot, cell, 0.1e-3), 5), robot, cell, job_id=1)
    out = tmp_path / "rep"
    assert layla(["report", str(tmp_path), "--out", str(out), "--no-plots"]) == 0
    text = capsys.readouterr().out
    assert f"the newest run, {new}; 1 older run(s) left out (--all" in " ".join(text.split())
    data = json.loads((out / "report.json").read_text())
    assert [(Path(c["csv"]).parent, c["job_id"]) for c in data["courses"]] == [(new, 1)]
    assert data["courses"][0]["figures"]["path_error_mean"] == pytest.approx(0.1e-3, abs=5e-6)
    assert layla(["report", str(tmp_path), "--all", "--out", str(out), "--no-plots"]) == 0
    assert "older run" not in capsys.readouterr().out
    data = json.loads((out / "report.json").read_text())
    assert sorted((Path(c["csv"]).parent.name, c["job_id"]) for c in data["courses"]) == [
        (old.name, 1),
        (old.name, 2),
        (new.name, 1),
    ]
    # one run directory given: that run, nothing left out
    assert layla(["report", str(old), "--out", str(out), "--no-plots"]) == 0
    assert "older run" not in capsys.readouterr().out
    assert len(json.loads((out / "report.json").read_text())["courses"]) == 2


def test_newest_run_order(tmp_path):
    import os

    files = []
    for name, mtime in (("run-20251231-235959", 300), ("run-20260101-000001", 100), ("other", 900)):
        d = tmp_path / name
        d.mkdir()
        files.append(d / "L1_C1_job1.csv")
        os.utime(d, (mtime, mtime))
    newest, older = rp.newest_run(files)
    # named runs by their time stamp (not mtime), a directory named otherwise before them
    assert newest == [tmp_path / "run-20260101-000001" / "L1_C1_job1.csv"]
    assert older == [tmp_path / "other", tmp_path / "run-20251231-235959"]
    assert rp.newest_run(files[:1]) == (files[:1], [])


# ------------------------------------------------------------------------------------------------
# a real emulated run: planner → daemon → RSI emulator (layla demo, one layer of three courses)
# ------------------------------------------------------------------------------------------------
@pytest.fixture
def emulated_run(demo_layer3):
    """The work directory of the shared demo (conftest ``demo_layer3``), once it ended well."""
    return demo_layer3.finished().work


def _png_size(path: Path) -> tuple[int, int]:
    b = path.read_bytes()
    assert b[:8] == b"\x89PNG\r\n\x1a\n", path
    return int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")


@pytest.mark.xdist_group("demo")
def test_demo_says_how_to_attach_and_report(demo_layer3):
    """The demo names its cell file for a second terminal and the report of this run."""
    run = demo_layer3.finished()
    emulated_run = run.work
    out = " ".join(run.out.read_text().split())
    cell_file = emulated_run / "cell.toml"
    assert (
        f"watch it from another terminal: layla status --cell {cell_file} or layla view --live --cell {cell_file}"
        in out
    )
    assert f"accuracy report of this run: layla report {emulated_run} --out {emulated_run / 'report'}" in out
    assert load_cell(cell_file).name == run.name


@pytest.mark.xdist_group("demo")  # the demo's tests share one (conftest demo_layer3): one worker
def test_report_of_an_emulated_run(emulated_run, tmp_path, capsys):
    out = tmp_path / "report"
    assert layla(["report", str(emulated_run), "--out", str(out)]) == 0
    term = capsys.readouterr().out
    assert "what the robot did against the plan" in term and "demo L3 C5" in term
    data = json.loads((out / "report.json").read_text())
    courses = data["courses"]
    # in laying order (job ids); the daemon may sequence the courses of a layer
    assert sorted((c["layer"], c["course"]) for c in courses) == [(3, 5), (3, 6), (3, 7)]
    assert [c["job_id"] for c in courses] == sorted(c["job_id"] for c in courses)
    for c in courses:
        f = c["figures"]
        summ = json.loads(Path(c["csv"]).with_suffix(".json").read_text())
        if f"rejoined job {c['job_id']}:" in (emulated_run / "daemon.log").read_text():
            # the robot stood still for cycles and the daemon rejoined the plan with a ramp (a
            # loaded machine): the course is laid, its timing is not the plan's; figures of the
            # undisturbed courses below
            assert c["outcome"] in ("done", "deviated") and c["outcome"] == summ["outcome"]
            continue
        assert not c["warnings"]
        # the daemon's verdict: done — or, only where the robot itself missed cycles (a loaded
        # machine: late replies it held, packets it skipped), deviated for the speed dips those
        # made and nothing else
        assert c["outcome"] == summ["outcome"]
        assert c["outcome"] == "done" or (c["outcome"] == "deviated" and c["deviations"] and summ["robot_late"] > 0)
        if c["outcome"] != "done":
            assert all(d.startswith("laydown speed within") for d in c["deviations"]), c["deviations"]
        # emulated servo: one cycle + a 20 ms first-order lag ⇒ 26 ms; asked: 10–60 ms
        assert 0.010 < f["delay"] < 0.060
        assert f["delay"] == pytest.approx(0.026, abs=0.002)
        # the executed path, delay removed
        assert f["path_error_mean"] < 0.1e-3 and f["path_error_max"] < 0.2e-3
        assert f["tracking_error_mean"] < 0.05e-3
        assert f["command_path_error_max"] < 1e-6
        assert f["lag_error_max"] > 2e-3  # without removing the delay the TCP is ≈ 2.6 mm behind
        # laydown speed measured within 1 % of planned on ≥ 95 % of the deposit — away from RSI
        # events: on a loaded 2-core machine the emulated robot misses cycles (lost packets, late
        # cycles the daemon answers by resending the sample), each a real ~10 mm dip the report
        # must show and attribute, not hide
        assert f["planned_speed"] == pytest.approx(summ["planned_speed"])
        assert f["quiet_share"] > 0.3
        assert f["speed_within_1pct_quiet"] >= 0.98 and f["speed_error_max_quiet"] < 1e-3
        if f["rsi_events"] == 0:
            assert f["speed_within_1pct"] >= 0.95
        assert f["speed_within_1pct"] >= f["quiet_share"] * f["speed_within_1pct_quiet"] - 1e-9
        assert f["measured_speed_mean"] == pytest.approx(f["planned_speed"], rel=0.02)
        assert f["deposit_length"] == pytest.approx(f["planned_length"], abs=1e-3)
        # joints within their limits as planned; RSI figures consistent with the daemon's summary
        assert max(max(v) for v in f["peak_pct"]["request"].values()) <= 100.0
        assert f["late_replies"] == summ["late_replies"] and f["ipoc_gaps"] == summ["ipoc_gaps"]
        assert f["latency_p99_us"] == pytest.approx(summ["latency_p99_us"], rel=1e-6)
        assert f["max_delay"] == summ["max_delay"]
    assert data["run"]["courses"] == 3
    md = (out / "report.md").read_text()
    assert md.count("### Laydown speed") == 3
    for c in courses:
        assert f"| demo L{c['layer']} C{c['course']} #{c['job_id']} | {c['outcome']} |" in md
        assert all(d in md for d in c["deviations"])
    kinds = (
        "top_view",
        "path_error",
        "laydown_speed",
        "laser",
        "joint_position",
        "joint_velocity",
        "joint_acceleration",
        "latency",
        "servo_delay",
    )
    for c in courses:
        key = f"demo_L{c['layer']}_C{c['course']}_job{c['job_id']}"
        for k in kinds:
            png = out / f"{key}_{k}.png"
            w, h = _png_size(png)
            assert w >= 400 and h >= 300 and png.stat().st_size > 10_000
            assert f"]({png.name})" in md
    assert _png_size(out / "run_latency.png")[0] >= 400
