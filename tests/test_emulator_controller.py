"""The RSI state machine, cycle by cycle, without sockets (deterministic)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from layla_planner.kinematics import fk
from layla_planner.robot import load_robot
from layla_planner.transforms import kuka_abc_from_matrix
from rsi_emulator.config import EmulatorConfig
from rsi_emulator.controller import Controller
from rsi_emulator.faults import FaultConfig
from rsi_emulator.protocol import parse_rob

START = (0.0, -90.0, 90.0, 0.0, 90.0, 0.0)


def sen(ipoc: int, ak=(0.0,) * 6, typ: str = "ImFree", stop: bool = False, decimals: int = 4) -> bytes:
    attrs = " ".join(f'A{i + 1}="{v:.{decimals}f}"' for i, v in enumerate(ak))
    return (
        f'<Sen Type="{typ}"><AK {attrs}/><IPOC>{ipoc}</IPOC>' + ("<Stop>1</Stop>" if stop else "") + "</Sen>"
    ).encode()


#: The default watchdogs (README "Watchdogs"); ``make`` leaves them off unless a test asks: most
#: tests here step the correction (0.01°-steps trip a KR C4-like jerk watchdog at 4 ms).
WATCHDOGS = dict(
    acc_watchdog_rad_s2=EmulatorConfig().acc_watchdog_rad_s2, jerk_watchdog_rad_s3=EmulatorConfig().jerk_watchdog_rad_s3
)


def make(**kw) -> Controller:
    kw.setdefault("ipoc_start", 1000)
    kw.setdefault("acc_watchdog_rad_s2", None)
    kw.setdefault("jerk_watchdog_rad_s3", None)
    return Controller(EmulatorConfig(**kw))


def cycle(c: Controller, ak=None, **kw):
    """One cycle: tick, send, then (if ``ak`` is given) the sensor's on-time reply."""
    t = c.tick()
    if t.data is not None:
        c.sent(t.ipoc)
        if ak is not None:
            assert c.receive(sen(t.ipoc, ak, **kw)) == "on-time"
    return t


def a1(value: float) -> tuple[float, ...]:
    return (value, 0.0, 0.0, 0.0, 0.0, 0.0)


def aipos(t) -> tuple[float, ...]:
    return parse_rob(t.data).aipos


# ---------------------------------------------------------------- IPOC, servo
@pytest.mark.parametrize("cycle_ms", [4, 12])
def test_ipoc_steps_by_the_cycle_with_or_without_replies(cycle_ms):
    c = make(cycle_ms=cycle_ms, ipoc_start=762192)
    ticks = [cycle(c, a1(0.0) if i % 2 else None) for i in range(20)]
    assert [parse_rob(t.data).ipoc for t in ticks] == [762192 + cycle_ms * i for i in range(20)]
    assert [t.t_s for t in ticks] == pytest.approx([i * cycle_ms / 1000 for i in range(20)])


def test_arbitrary_ipoc_start_is_reproducible():
    a, b, other = (Controller(EmulatorConfig(seed=s)).tick().ipoc for s in (5, 5, 6))
    assert a == b != other
    assert a % 4 == 0 and a >= 100_000


def test_correction_reaches_aipos_after_one_cycle_of_delay():
    c = make(servo_lag_s=0.0)
    ticks = [cycle(c, (0.001 * i, 0, 0, 0, 0, -0.002 * i)) for i in range(30)]
    for i in range(28):
        # the reply to packet i commands start + AK in cycle i+1 and is the actual of packet i+2
        assert ticks[i + 1].q_cmd[0] == pytest.approx(0.001 * i)
        assert aipos(ticks[i + 2])[0] == round(0.001 * i, 4)
        assert aipos(ticks[i + 2])[5] == round(-0.002 * i, 4)
        assert parse_rob(ticks[i].data).aspos == START  # setpoint without the correction


def test_servo_lag_is_first_order():
    lag = 0.02
    c = make(servo_lag_s=lag)
    ticks = [cycle(c, a1(0.02)) for _ in range(40)]
    alpha = 1 - math.exp(-0.004 / lag)
    for m in range(1, 39):  # the command changes at tick 1
        expected = 0.02 * (1 - (1 - alpha) ** m)
        assert ticks[1 + m].q_act[0] == pytest.approx(expected, abs=1e-12)
        assert aipos(ticks[1 + m])[0] == round(expected, 4)


def test_feedback_is_quantised_and_cartesian_is_the_flange_pose():
    c = make(servo_lag_s=0.0, start_deg=(10.0, -80.0, 100.0, 5.0, 60.0, -20.0))
    ticks = [cycle(c, (0.123456, 0.0654321, -0.01, 0.02, -0.03, 0.04)) for _ in range(5)]
    p = parse_rob(ticks[4].data)
    assert p.aipos == (10.1235, -79.9346, 99.99, 5.02, 59.97, -19.96)
    robot = load_robot()
    for got, q in ((p.rist, p.aipos), (p.rsol, p.aspos)):
        T = fk(robot, np.radians(q))
        want = [*(T[:3, 3] * 1000), *np.degrees(kuka_abc_from_matrix(T[:3, :3]))]
        assert got == pytest.approx(want, abs=1e-4)


def test_encoder_noise_is_seeded_and_quantised():
    def run(seed):
        c = make(noise_deg=0.01, seed=seed)
        return np.array([aipos(cycle(c, a1(0.0))) for _ in range(400)])

    a, b, other = run(1), run(1), run(2)
    assert (a == b).all() and not (a == other).all()
    dev = a - np.array(START)
    assert dev.std() == pytest.approx(0.01, rel=0.15)
    assert np.all(np.abs(dev * 1e4 - np.round(dev * 1e4)) < 1e-6)  # 4 decimals


# ---------------------------------------------------------------- Delay, Timeout, HOLDON
@pytest.mark.parametrize("timeout", [1, 3, 100])
def test_timeout_after_exactly_timeout_late_cycles(timeout):
    c = make(timeout=timeout)
    ticks = []
    while (t := cycle(c)).data is not None:
        ticks.append(t)
    assert [t.delay for t in ticks] == list(range(timeout))
    assert c.stop_reason.code == "timeout" and c.stop_reason.error
    assert c.stop_reason.tick == timeout and c.stop_reason.ipoc == 1000 + 4 * timeout
    assert f"{timeout} consecutive cycles" in c.stop_reason.message
    assert c.counters.late_cycles == timeout and c.counters.max_delay == timeout
    with pytest.raises(RuntimeError, match="RSI has stopped"):
        c.tick()
    assert c.receive(sen(ticks[-1].ipoc)) == "after-stop"


def test_delay_counts_consecutive_late_cycles_and_resets():
    c = make(timeout=5)
    answered = [True] * 5 + [False] * 4 + [True] * 3 + [False] * 4 + [True] * 2
    ticks = [cycle(c, a1(0.0) if ok else None) for ok in answered]
    assert [t.delay for t in ticks] == [0] * 6 + [1, 2, 3, 4] + [0, 0, 0] + [1, 2, 3, 4] + [0]
    assert [t.late for t in ticks] == [t.delay > 0 for t in ticks]
    assert c.stop_reason is None and c.counters.late_cycles == 8 and c.counters.max_delay == 4


def test_holdon_keeps_the_last_correction():
    c = make(servo_lag_s=0.0, holdon=True)
    ticks = [cycle(c, a1(0.01)) for _ in range(5)] + [cycle(c) for _ in range(5)]
    assert [aipos(t)[0] for t in ticks[2:]] == [0.01] * 8
    assert [t.q_cmd[0] for t in ticks[5:]] == pytest.approx([0.01] * 5)


def test_without_holdon_the_correction_falls_back_to_zero():
    c = make(servo_lag_s=0.0, holdon=False)
    ticks = [cycle(c, a1(0.01)) for _ in range(5)] + [cycle(c) for _ in range(3)] + [cycle(c, a1(0.01))] * 1
    # packet 5 is not answered → the command of cycle 6 is zero → AIPos of packet 7
    assert [aipos(t)[0] for t in ticks] == [0.0, 0.0, 0.01, 0.01, 0.01, 0.01, 0.01, 0.0, 0.0]
    assert ticks[5].q_cmd[0] == 0.01 and ticks[6].q_cmd[0] == 0.0


def _moving_a1(
    c: Controller,
    v_rad_s: float,
    cycles: int,
    skip: set[int] = frozenset(),
    resend: bool = True,
    double: set[int] = frozenset(),
) -> list:
    """Accelerate A1 at 2 rad/s² to ``v_rad_s`` then cruise (the cell's limits: 2 rad/s², jerk
    steps of 500 rad/s³ at 4 ms); no reply in the cycles in ``skip`` — then, with ``resend``, the
    sensor sends the sample the robot did not take (as the daemon does), without it jumps to the
    sample of the clock (a catch-up); in the cycles in ``double`` it skips one sample (a double step)."""
    a = math.degrees(2.0)
    v = math.degrees(v_rad_s)
    t_acc = v / a
    out = []
    j = -1  # sample index (sample 0: at rest)
    for i in range(cycles):
        j += 1 + (i in double)
        t = j * 0.004
        x = 0.5 * a * t * t if t < t_acc else 0.5 * a * t_acc**2 + v * (t - t_acc)
        if i in skip and resend:
            j -= 1
        out.append(cycle(c, None if i in skip else a1(x), decimals=6))
        if out[-1].data is None:
            break
    return out


@pytest.mark.parametrize("v", [0.3, 1.0, 1.9])
def test_a_late_reply_while_moving_is_the_robots_hold_not_a_fault(v):
    """HOLDON holds the command for the late cycle; the watchdogs judge the stream the sensor
    sent, so a sensor that resends the sample the robot missed never trips them."""
    c = make(
        servo_lag_s=0.0, holdon=True, axiscorr_lower_deg=(-180.0,) * 6, axiscorr_upper_deg=(180.0,) * 6, **WATCHDOGS
    )
    ticks = _moving_a1(c, v, 300, skip={120, 250})
    assert c.stop_reason is None and c.counters.late_cycles == 2 and c.counters.held == 2
    assert [t.k for t in ticks if t.held] == [121, 251]
    assert ticks[121].q_cmd == ticks[120].q_cmd and ticks[121].rx is None and ticks[122].rx is not None


@pytest.mark.parametrize("v", [0.05, 0.3])
def test_after_two_held_cycles_in_a_row_a_restart_at_full_speed_trips(v):
    """From the second held cycle in a row the axes stand still: a sensor that then resends and
    goes on at full speed commands a velocity step from rest (the daemon rejoins with a ramp)."""
    c = make(
        servo_lag_s=0.0, holdon=True, axiscorr_lower_deg=(-180.0,) * 6, axiscorr_upper_deg=(180.0,) * 6, **WATCHDOGS
    )
    _moving_a1(c, v, 300, skip={250, 251})
    r = c.stop_reason
    assert r is not None and r.code in ("acceleration", "jerk") and r.axis == "A1" and r.tick == 253


def test_a_catch_up_after_a_late_reply_trips_the_watchdog():
    """Without the resend the stream the sensor sent skips a sample: a double step."""
    c = make(servo_lag_s=0.0, holdon=True, **WATCHDOGS)
    _moving_a1(c, 0.1, 300, skip={120}, resend=False)
    r = c.stop_reason
    assert r is not None and r.code == "jerk" and r.axis == "A1" and r.tick == 122  # the first received sample after
    assert r.value == pytest.approx(0.1 / 0.004**2, rel=0.02) and r.limit == WATCHDOGS["jerk_watchdog_rad_s3"]


@pytest.mark.parametrize("v", [0.01, 0.05, 0.38])
def test_a_double_step_at_laydown_speed_trips_the_watchdog(v):
    """A1 at deposit speeds of the reference cell (0.1 m/s at the TCP: 0.01–0.4 rad/s on the
    moving axes) with one sample skipped trips; the same motion without it does not."""
    c = make(servo_lag_s=0.0, **WATCHDOGS)
    _moving_a1(c, v, 400)
    assert c.stop_reason is None
    c = make(servo_lag_s=0.0, **WATCHDOGS)
    _moving_a1(c, v, 400, double={300})
    r = c.stop_reason
    assert r is not None and r.code in ("acceleration", "jerk") and r.axis == "A1" and r.tick in (301, 302)
    assert r.code == ("acceleration" if v / 0.004 > WATCHDOGS["acc_watchdog_rad_s2"] else "jerk")


def test_without_holdon_a_late_reply_makes_the_robot_jump_and_trip():
    c = make(servo_lag_s=0.0, holdon=False, **WATCHDOGS)
    ticks = _moving_a1(c, 0.05, 100)
    assert c.stop_reason is None
    t = cycle(c)  # no reply → the correction falls back to zero in the next cycle
    assert t.data is not None
    cycle(c)
    r = c.stop_reason
    assert r.code == "acceleration" and r.axis == "A1"
    assert "A1 command gear torque" in r.message and "exceeds the watchdog limit 40.0 rad/s²" in r.message
    x1, x2 = t.q_cmd[0], ticks[-1].q_cmd[0]  # back to 0 from x1, x2
    assert r.value == pytest.approx(math.radians(abs(0.0 - 2 * x1 + x2)) / 0.004**2, rel=1e-6)


# ---------------------------------------------------------------- AXISCORR
def test_axiscorr_clamps_without_monitor():
    c = make(servo_lag_s=0.0, axiscorr_lower_deg=(-0.05,) * 6, axiscorr_upper_deg=(0.05,) * 6, axiscorr_monitor=False)
    ticks = [cycle(c, (0.04, -0.04, 0, 0, 0, 0)) for _ in range(3)] + [
        cycle(c, (0.08, -0.09, 0, 0, 0, 0)) for _ in range(4)
    ]
    assert c.stop_reason is None
    assert aipos(ticks[-1])[:2] == (0.05, -90.05)
    assert c.counters.clamped == 3  # cycles 4, 5, 6 command the replies to packets 3, 4, 5


def test_axiscorr_monitor_stops_with_axis_value_and_limit():
    c = make(axiscorr_lower_deg=(-90.0,) * 6, axiscorr_upper_deg=(90.0, 90.0, 0.05, 90.0, 90.0, 90.0))
    for _ in range(3):
        cycle(c, (0, 0, 0.04, 0, 0, 0))
    t = cycle(c, (0, 0, 0.08, 0, 0, 0))
    assert t.data is not None  # the reply is applied in the next cycle
    t = cycle(c)
    assert t.data is None and t.stop.code == "axiscorr"
    r = c.stop_reason
    assert (r.axis, r.value, r.limit, r.error) == ("A3", 0.08, 0.05, True)
    assert r.message == "AXISCORR monitor: A3 correction 0.0800° outside [-90.0000, 0.0500]°"


# ---------------------------------------------------------------- limit monitors
def _ruckig_path(robot, start_deg, target_deg, dt):
    from ruckig import InputParameter, OutputParameter, Result, Ruckig

    otg, inp, out = Ruckig(6, dt), InputParameter(6), OutputParameter(6)
    inp.current_position = np.radians(start_deg).tolist()
    inp.target_position = np.radians(target_deg).tolist()
    inp.max_velocity = (0.98 * robot.vel_max).tolist()
    inp.max_acceleration = [2.0] * 6
    inp.max_jerk = [20.0] * 6
    path = []
    while otg.update(inp, out) in (Result.Working, Result.Finished):
        path.append(np.degrees(out.new_position))
        out.pass_to_input(inp)
        if (
            len(path) > 1
            and np.allclose(path[-1], np.degrees(inp.target_position))
            and np.allclose(out.new_velocity, 0)
        ):
            break
    return np.array(path)


@pytest.mark.parametrize("cycle_ms", [4, 12])
def test_a_well_planned_trajectory_never_trips(cycle_ms):
    robot = load_robot()
    target = (120.0, -40.0, 20.0, 200.0, -60.0, 300.0)  # long moves: cruise at 98 % of vel_max
    path = _ruckig_path(robot, START, target, cycle_ms / 1000)
    c = Controller(
        EmulatorConfig(
            ipoc_start=0, cycle_ms=cycle_ms, axiscorr_lower_deg=(-400.0,) * 6, axiscorr_upper_deg=(400.0,) * 6
        ),
        robot,
    )
    for q in path:
        t = cycle(c, tuple(q - np.array(START)))  # quantised to 4 decimals by the reply
        assert t.data is not None, c.stop_reason
    for _ in range(60):
        t = cycle(c, tuple(path[-1] - np.array(START)))
    assert c.stop_reason is None
    assert aipos(t) == pytest.approx(target, abs=1e-4)


@pytest.mark.parametrize("axis", range(6))
def test_a_one_degree_step_trips_command_gear_torque(axis):
    c = make(**WATCHDOGS)
    step = [0.0] * 6
    for _ in range(3):
        cycle(c, tuple(step))
    step[axis] = 1.0
    cycle(c, tuple(step))
    cycle(c)
    r = c.stop_reason
    assert r.code == "acceleration" and r.axis == f"A{axis + 1}"
    assert r.value == pytest.approx(math.radians(1.0) / 0.004**2) and r.limit == 40.0
    assert r.message.startswith(f"A{axis + 1} command gear torque: commanded acceleration 1090.8 rad/s²")


@pytest.mark.parametrize("cycles", [1, 3])
def test_jerk_watchdog_alone_trips_on_a_step(cycles):
    c = make(acc_watchdog_rad_s2=None, jerk_watchdog_rad_s3=800.0, watchdog_cycles=cycles)
    cycle(c, (0, 0, 0, 0, 0.5, 0))
    cycle(c)
    r = c.stop_reason
    assert (r.code, r.axis) == ("jerk", "A5")
    assert r.value == pytest.approx(math.radians(0.5) / (0.004 * cycles) ** 3) and "rad/s³" in r.message


def test_speed_limit_names_axis_value_and_limit():
    c = make(acc_watchdog_rad_s2=None, jerk_watchdog_rad_s3=None)
    i = 0
    while c.stop_reason is None:
        i += 1
        cycle(c, a1(0.6 * i))
    r = c.stop_reason
    limit = 123.0 * 1.01  # published A1 speed of the KR 210 R2700 extra, 1 % margin
    assert (r.code, r.axis) == ("speed-limit", "A1")
    assert r.limit == pytest.approx(limit) and r.value == pytest.approx(0.6 * 3 / 0.012)
    assert r.message == f"A1 commanded speed 150.00 °/s exceeds the limit {limit:.2f} °/s"


@pytest.mark.parametrize(
    "axis, start, direction, limit, sign", [(0, 184.95, +1, 185.0, "+"), (2, -119.95, -1, -120.0, "-")]
)
def test_software_limit_switch(axis, start, direction, limit, sign):
    s = list(START)
    s[axis] = start
    c = make(start_deg=tuple(s))
    i = 0
    while c.stop_reason is None:
        i += 1
        corr = [0.0] * 6
        corr[axis] = direction * 0.01 * i
        cycle(c, tuple(corr))
    r = c.stop_reason
    assert (r.code, r.axis, r.limit) == ("position-limit", f"A{axis + 1}", limit)
    assert r.value == pytest.approx(limit + direction * 0.01)
    assert r.message == (
        f"Software limit switch {sign}A{axis + 1}: commanded {limit + direction * 0.01:.4f}° beyond {limit:.4f}°"
    )


def test_start_outside_the_limits_is_refused():
    with pytest.raises(ValueError, match="A2=0.0° is outside the software limits"):
        make(start_deg=(0.0, 0.0, 90.0, 0.0, 90.0, 0.0))


# ---------------------------------------------------------------- replies, Stop, faults
def test_reply_classification():
    c = make()
    t0 = cycle(c)
    assert c.receive(sen(t0.ipoc)) == "on-time"
    assert c.receive(sen(t0.ipoc)) == "duplicate"
    t1 = cycle(c)
    assert c.receive(sen(t0.ipoc)) == "stale"
    assert c.receive(sen(t1.ipoc + 4)) == "wrong-ipoc"
    assert c.receive(sen(t1.ipoc + 1)) == "wrong-ipoc"
    assert c.receive(b"<Sen/>") == "malformed"
    assert c.receive(sen(t1.ipoc, typ="Other")) == "wrong-type"
    assert c.counters.last_reject == 'wrong type: Type="Other", expected Type="ImFree"'
    assert c.receive(sen(t1.ipoc)) == "on-time"
    n = c.counters
    assert (n.on_time, n.duplicates, n.stale, n.wrong_ipoc, n.malformed, n.wrong_type) == (2, 1, 1, 2, 1, 1)
    assert n.rejected == 6


def test_stop_flag_ends_cleanly_after_applying_the_last_correction():
    c = make(servo_lag_s=0.0)
    cycle(c, a1(0.01))
    cycle(c, a1(0.02), stop=True)
    t = cycle(c)
    assert t.data is None and t.q_cmd[0] == pytest.approx(0.02)
    r = c.stop_reason
    assert r.code == "stop-flag" and not r.error and "<Stop>1</Stop>" in r.message


def test_estop_at_a_given_time():
    c = make(faults=FaultConfig(estop_at_s=0.1))
    n = 0
    while cycle(c, a1(0.0)).data is not None:
        n += 1
    assert n == 25 and c.stop_reason.code == "estop" and c.stop_reason.error


def test_an_axes_stall_after_the_laser_starts_that_far_into_the_deposit():
    """``stall_after_laser_s``: the stall is placed from the first reply commanding laser power
    (however long the robot moved before), not from the start."""
    c = make(servo_lag_s=0.0, faults=FaultConfig(stall_after_laser_s=0.02, stall_for_s=0.02))
    pos = []
    for i in range(40):
        t = c.tick()
        c.sent(t.ipoc)
        laser = "<Laser>%.4f</Laser>" % (1.0 if i >= 20 else 0.0)
        ak = 'A1="%.4f" A2="0" A3="0" A4="0" A5="0" A6="0"' % (0.001 * i)
        c.receive(f'<Sen Type="ImFree"><AK {ak}/>{laser}<IPOC>{t.ipoc}</IPOC></Sen>'.encode())
        pos.append(aipos(t)[0])
    assert c.faults.laser_on_at == pytest.approx(21 * 0.004)  # taken in the cycle after
    still = [i for i in range(3, 40) if pos[i] == pos[i - 1]]
    assert still == [26, 27, 28, 29, 30], pos  # frozen for 20 ms from 20 ms after the laser came on
    with pytest.raises(ValueError):
        FaultConfig(stall_at_s=1.0, stall_after_laser_s=1.0)
    with pytest.raises(ValueError):
        FaultConfig(stall_after_laser_s=-1.0)
    with pytest.raises(ValueError):
        FaultConfig(stall_at_laser_off=True, stall_kind="axes")
    with pytest.raises(ValueError):
        FaultConfig(stall_at_laser_off=True, stall_kind="replies", stall_at_s=1.0)


def test_axes_stall_freezes_the_actual_position():
    c = make(servo_lag_s=0.0, faults=FaultConfig(stall_at_s=0.04, stall_for_s=0.02))
    ticks = [cycle(c, a1(0.001 * i)) for i in range(30)]
    pos = [aipos(t)[0] for t in ticks]
    assert pos[9] == 0.007 and pos[10:15] == [0.007] * 5  # frozen for 20 ms from t = 40 ms
    assert pos[15] == 0.013 and pos[20] == 0.018  # then following the command again
    assert ticks[12].q_cmd[0] == pytest.approx(0.011)  # the command kept going
