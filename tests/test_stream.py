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


def test_resend_and_freeze_at_a_join_stay_within_the_new_segment():
    """The reply carrying a segment's first sample came late, and the robot then held several
    cycles: nothing steps back into the segment before it (it is gone), and the freeze holds
    at a sample of this segment — never at index −1, which is its *last* sample (the robot
    was once sent to the end of a transfer, home, in one tick)."""
    st = CommandStream(START, START)
    add(st, (3,), (4, 0.01))
    got = [st.next_sample() for _ in range(4)]  # ..., the second segment's sample 0
    assert not st.resend()  # its first sample: not taken back
    assert st.freeze() == 0
    got += [st.next_sample() for _ in range(2)]
    assert [(s.n, i) for s, i in got] == [(3, 0), (3, 1), (3, 2), (4, 0), (4, 0), (4, 0)]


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
