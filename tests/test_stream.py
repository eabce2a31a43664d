"""The command stream the reply path plays, and the laser delay."""

from __future__ import annotations

import numpy as np

from layla_daemon.executor import delayed
import pytest

from layla_daemon.stream import CommandStream, UncheckedBlock, make_segment

START = np.radians([90.0, -59.6, 59.6, 0.0, 90.0, 0.0])


def seg(n, offset=0.0, kind="transfer", after=None):
    q = START + np.outer(np.arange(n) * 1e-3 + offset, np.ones(6))
    return make_segment(kind, q, START, after=after)


def add(st, *segs_args):
    """Append segments built by ``seg(*args)``, each marked as checked after the stream's tail."""
    for args in segs_args:
        st.append(seg(*args, after=st.tail_history()))


def test_samples_advance_per_packet_then_hold_and_events_are_reported():
    events = []
    st = CommandStream(START, START, on_event=lambda what, s: events.append((what, s.kind)))
    add(st, (3,), (2, 0.01, "course"))
    got = [st.next_sample() for _ in range(8)]
    idx = [(s.kind, i) for s, i in got]
    assert idx == [
        ("transfer", 0),
        ("transfer", 1),
        ("transfer", 2),
        ("course", 0),
        ("course", 1),
        ("course", 1),
        ("course", 1),
        ("course", 1),
    ]  # then it holds the last command
    assert ("start", "transfer") in events and ("end", "transfer") in events
    assert events.count(("end", "course")) == 1  # announced once, when the hold begins
    assert st.idle()


def test_resend_repeats_what_the_robot_did_not_take():
    st = CommandStream(START, START)
    add(st, (10,))
    sent = [st.next_sample()[1] for _ in range(4)]
    st.resend()  # the robot's Delay said our last reply came late
    sent += [st.next_sample()[1] for _ in range(2)]
    assert sent == [0, 1, 2, 3, 3, 4]


def test_a_late_reply_at_a_join_is_resent_and_a_freeze_there_holds_where_the_robot_is():
    """The reply carrying a segment's first sample came late: that sample is sent again (a
    double step otherwise — last session's campaign saw A6 commanded 0.0565°, 0, 0.113° in
    three cycles, 61.6 rad/s² against the robot's 40). When the robot then holds several
    cycles, the freeze holds at the command the segment follows (the segment before's last,
    which the robot holds) — never at index −1, which is the segment's *last* sample (the
    robot was once sent to the end of a transfer, home, in one tick)."""
    st = CommandStream(START, START)
    add(st, (3,), (4, 0.01))
    got = [st.next_sample() for _ in range(4)]  # ..., the second segment's sample 0
    assert st.resend()  # its first sample: sent again
    got.append(st.next_sample())
    assert [(s.n, i) for s, i in got] == [(3, 0), (3, 1), (3, 2), (4, 0), (4, 0)]
    assert st.resend()  # late again: back to before the first sample
    assert np.array_equal(st.held_command(), got[2][0].q[2])  # the robot holds the transfer's end
    assert st.freeze() == -1
    held = [st.next_sample() for _ in range(3)]
    assert all(s.kind == "hold" and s.n == 1 and np.array_equal(s.q[0], got[2][0].q[2]) for s, _ in held)
    assert [i for _, i in held] == [0, 0, 0]
    assert not st.resend()  # replies while frozen repeat the hold: nothing to take back


def test_a_freeze_before_the_first_sample_rejoins_or_splices_from_the_held_command():
    st = CommandStream(START, START)
    add(st, (3,), (6, 0.01))
    for _ in range(4):
        st.next_sample()
    st.resend()
    st.freeze()
    cur = st.current
    held = np.repeat(st.held_command()[None], 3, axis=0)
    with pytest.raises(UncheckedBlock):  # checked after the segment's own first sample: refused
        st.rejoin(cur.id, 0, make_segment(cur.kind, cur.q[1:], START, after=np.repeat(cur.q[:1], 3, axis=0)))
    tail = make_segment(cur.kind, cur.q, START, after=held)
    st.rejoin(cur.id, 0, tail)
    assert not st.frozen and st.current.id == cur.id and np.array_equal(st.history(), held)
    got = [st.next_sample() for _ in range(6)]
    assert [i for _, i in got] == [0, 1, 2, 3, 4, 5] and all(s.id == cur.id for s, _ in got)

    # the same hold, stopped there instead: the segment keeps no sample, the stop follows the hold
    st = CommandStream(START, START)
    add(st, (3,), (6, 0.01))
    for _ in range(4):
        st.next_sample()
    st.resend()
    st.freeze()
    h = st.held_command()[None]
    st.replace_rest(0, make_segment("stop", h, START, after=np.repeat(h, 3, axis=0)))
    got = [st.next_sample() for _ in range(2)]
    assert [s.kind for s, _ in got] == ["stop", "stop"] and all(np.array_equal(s.q[i], h[0]) for s, i in got)


def _rob(ipoc: int, delay: int) -> bytes:
    return (
        b'<Rob Type="KUKA"><AIPos A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/>'
        b'<Delay D="%d"/><IPOC>%d</IPOC></Rob>' % (delay, ipoc)
    )


class _Wire:
    def __init__(self):
        self.sent: list[bytes] = []

    def sendto(self, data, addr):
        self.sent.append(data)


@pytest.mark.parametrize("seed", range(40))
def test_late_replies_anywhere_never_make_the_robot_skip_a_sample(seed):
    """The reply path (:class:`~layla_daemon.loop.RsiEndpoint` and the stream) against a robot
    that takes a reply only when it is on time and else holds, counting its ``Delay`` as a KR C4
    does. The plan is one ramp split into segments at random joins, with a stop spliced in
    mid-way; replies come late at random, in runs of one to three, most often at the joins and
    the splice. Judged by the commands the robot applied: it never skips a sample of what was
    streamed (a double step) and never steps back; a hold of two or more cycles freezes the
    stream, and the test rejoins from the held command as the executor does."""
    from rsi_emulator.protocol import parse_sen

    from layla_daemon.loop import RsiEndpoint

    rng = np.random.default_rng(seed)
    n = 120
    ramp = START + np.outer(np.arange(n) * 1e-3, np.ones(6))  # sample k moves every axis to k mrad
    cuts = np.sort(rng.choice(np.arange(1, n - 1), size=rng.integers(2, 7), replace=False))
    ep = RsiEndpoint(robot_host=None, rejoin_after_held=2)
    ep.transport = _Wire()
    ep.stream = st = CommandStream(START, START)
    for part in np.split(ramp, cuts):
        st.append(make_segment("course", part, START, after=st.tail_history()))
    splice_at_cycle = int(rng.integers(20, 100))
    joins: set[int] = set()
    applied = [0]  # ramp index the robot is at (START is sample 0)
    delay = 0
    late_run = 0
    for cycle in range(400):
        ep.datagram_received(_rob(1000 + 4 * cycle, delay), ("127.0.0.1", 49152))
        reply = parse_sen(ep.transport.sent[-1])
        k = int(round(np.radians(reply.ak[0]) * 1e3))
        if st.index <= 1 and st.advanced:
            joins.add(cycle)
        if late_run == 0 and rng.random() < (0.5 if cycle in joins or cycle == splice_at_cycle else 0.08):
            late_run = int(rng.integers(1, 4))
        if late_run:
            late_run -= 1
            delay += 1
        else:
            delay = 0
            assert k - applied[-1] in (0, 1), f"cycle {cycle}: the robot stepped from sample {applied[-1]} to {k}"
            applied.append(k)
        if cycle == splice_at_cycle and not st.frozen:  # an abort: a stop spliced at the next sample
            at = max(st.index, 1)
            if at < st.current.n - 1:
                h = st.history_before(at)
                stop = ramp[int(round((h[-1, 0] - START[0]) * 1e3)) + 1 :][:5]
                st.replace_rest(at, make_segment("stop", stop, START, after=h))
        if st.frozen and delay == 0:  # the robot takes replies again: rejoin from where it holds
            cur, at = st.current, st.index
            held = st.held_command()
            k_held = int(round((held[0] - START[0]) * 1e3))
            rest = ramp[k_held + 1 : int(round((cur.q[-1, 0] - START[0]) * 1e3)) + 1]
            if len(rest):
                st.rejoin(cur.id, at, make_segment(cur.kind, rest, START, after=np.repeat(held[None], 3, axis=0)))
            else:
                st.unfreeze()
    assert applied[-1] > 0 and np.all(np.diff(applied) >= 0)


def test_no_resend_steps_back_from_a_hold():
    """The reply that came late repeated the sample the robot holds at (frozen after a
    multi-cycle hold, and just after the rejoin is spliced): nothing is taken back — stepping
    back would send the robot backwards, a jerk far beyond its limits."""
    st = CommandStream(START, START)
    add(st, (10,))
    sent = [st.next_sample()[1] for _ in range(4)]  # 0..3; the robot took 0..2 and holds at 2
    assert st.resend()
    assert st.freeze() == 2
    sent += [st.next_sample()[1] for _ in range(2)]  # the held sample, twice
    assert not st.resend()  # a frozen reply came late: the robot holds at 2 anyway
    st.unfreeze()  # (the rejoin splices here)
    assert not st.resend()  # the last reply sent was the held sample
    sent += [st.next_sample()[1] for _ in range(2)]
    assert sent == [0, 1, 2, 3, 2, 2, 3, 4]
    st.index = st.current.n
    st.next_sample()  # holding at the end: nothing advanced
    assert not st.resend()


def test_a_frozen_stream_splices_only_a_block_from_the_rest_the_robot_holds_at():
    """While frozen the robot stands still at the held sample: a stop checked against the
    commands streamed before (moving) would restart it with a step — refused; a block checked
    after three times the held sample is spliced."""
    st = CommandStream(START, START)
    add(st, (10,))
    for _ in range(5):
        st.next_sample()
    assert st.resend() and st.freeze() == 3
    at = st.index
    moving = make_segment("stop", START + 0.0045, START, after=st.history_before(at))
    with pytest.raises(UncheckedBlock):
        st.replace_rest(at, moving)
    held = st.current.q[at - 1 : at]
    st.replace_rest(at, make_segment("stop", held, START, after=np.repeat(held, 3, axis=0)))
    assert not st.frozen
    got = [st.next_sample() for _ in range(2)]  # the stop (at the held sample), then holding there
    assert [s.kind for s, _ in got] == ["stop", "stop"] and all(np.array_equal(s.q[i], held[0]) for s, i in got)


def test_datagram_carries_the_correction_and_the_ipoc():
    st = CommandStream(START, START)
    add(st, (2, 0.5))
    msg, s, i = st.datagram(1234)
    assert msg.startswith(b'<Sen Type="ImFree"><AK A1="28.647890" ') and msg.endswith(b"<IPOC>1234</IPOC></Sen>")


def test_laser_delay():
    laser = np.array([0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    assert np.array_equal(delayed(laser, 0), laser)
    assert np.array_equal(delayed(laser, 2), [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0])


def test_a_block_not_checked_against_what_it_follows_is_never_queued():
    st = CommandStream(START, START)
    with pytest.raises(UncheckedBlock):
        st.append(seg(5))  # no history at all
    with pytest.raises(UncheckedBlock):
        st.append(seg(5, after=np.repeat(START[None] + 1e-3, 3, axis=0)))  # checked after other commands
    add(st, (5,))
    with pytest.raises(UncheckedBlock):  # checked after the hold, but a segment is queued since
        st.append(seg(3, after=np.repeat(START[None], 3, axis=0)))
    assert len(st.pending) == 1


def test_a_splice_keeps_every_sent_sample_and_follows_exactly_the_last_three():
    st = CommandStream(START, START)
    add(st, (20,))
    sent = [st.next_sample()[1] for _ in range(6)]  # samples 0..5 are out
    at = st.index
    q = st.current.q
    stop = START + 1e-3 * 5.5 + np.zeros((4, 6))
    with pytest.raises(UncheckedBlock):  # cannot splice into what was sent
        st.replace_rest(at - 1, make_segment("stop", stop, START, after=q[at - 4 : at - 1]))
    # the old defect: a stop planned to follow sample `at` spliced in place of it (a skipped tick)
    with pytest.raises(UncheckedBlock):
        st.replace_rest(at, make_segment("stop", stop, START, after=q[at - 2 : at + 1]))
    st.replace_rest(at, make_segment("stop", stop, START, after=st.history_before(at)))
    played = [st.next_sample() for _ in range(5)]
    assert sent == [0, 1, 2, 3, 4, 5]
    assert [(s.kind, i) for s, i in played] == [("stop", 0), ("stop", 1), ("stop", 2), ("stop", 3), ("stop", 3)]


def test_history_reaches_back_into_what_a_segment_follows():
    st = CommandStream(START, START)
    add(st, (4,), (2, 0.01, "course"))
    for _ in range(5):
        st.next_sample()  # 4 transfer samples, then course sample 0
    assert st.current.kind == "course" and st.index == 1
    h = st.history_before(1, 4)
    want = np.vstack((START + np.outer(np.arange(1, 4) * 1e-3, np.ones(6)), START + 0.01))
    assert np.allclose(h, want, atol=0, rtol=0)
