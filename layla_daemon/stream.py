"""The command stream: precomputed segments the 4 ms reply path plays one sample per packet.

A :class:`Segment` is a block of joint commands (rad) with the axis corrections of every tick
precomputed (AK, degrees, relative to the RSI start), built and checked off the reply path.
The :class:`CommandStream` formats one ``<Sen>`` reply per robot packet — the current
segment's next sample, then the next queued segment's first, and when nothing is queued the
last command again (hold). Samples advance per packet the robot sends and *takes*: never by
the host clock, and when the robot's ``Delay`` says our previous reply came too late (so the
robot held instead of applying it), that sample is sent again — a late or lost packet delays
the motion by a cycle instead of making it jump.

Segment starts and ends are reported through a callback *scheduled* on the event loop, so the
reply path does no work beyond picking bytes.

Every block is checked as it will be streamed: a :class:`Segment` carries ``after``, the three
commands it was checked to follow (:func:`layla_daemon.safety.check_commands`), and the stream
refuses (:class:`UncheckedBlock`) to append or splice a block whose ``after`` is not exactly
what it will follow — a block checked against one history can never be played after another,
and a splice can never skip or repeat a tick.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from layla_planner.trajectory import APPROACH, DEPOSIT, PHASES, RETRACT  # noqa: F401  (phase codes of the stream)

from layla_kuka.rsi import format_sen

#: Phase codes of a streamed sample: a course's own (:data:`layla_planner.trajectory.PHASES`),
#: then what the daemon adds around and between courses.
PHASE_NAMES = PHASES + ("transfer", "stop", "hold")
TRANSFER, STOP, HOLD = range(len(PHASES), len(PHASE_NAMES))

_ids = itertools.count(1)


class UncheckedBlock(ValueError):
    """A segment was not checked against the commands it would follow in the stream."""


@dataclass(eq=False)
class Segment:
    """A block of commands.

    Attributes:
        kind: 'transfer', 'course', 'stop' or 'hold'.
        q: (n, 6) joint commands, rad.
        phase: (n,) uint8 phase codes (PHASE_NAMES).
        s: (n,) arc length along the course (m) or 0.
        laser: (n,) laser power fraction.
        job_id: the queue job a course (or its stop) belongs to.
        ak: per tick the six axis corrections, degrees (Python floats, ready to format).
        stop_at_end: send ``<Stop>1</Stop>`` with the last sample (ends RSI on the robot).
        after: (3, 6) the commands, oldest first, this block was checked to follow (rad); the
            stream plays it only right after exactly those.
    """

    kind: str
    q: np.ndarray
    phase: np.ndarray
    s: np.ndarray
    laser: np.ndarray
    job_id: int | None = None
    ak: list[list[float]] = field(default_factory=list)
    stop_at_end: bool = False
    id: int = field(default_factory=lambda: next(_ids))
    after: np.ndarray | None = None
    #: a one-sample hold at ``after[-1]``: what the stream sends while frozen before this
    #: block's first sample (set when the block enters the stream, off the reply path)
    hold_before: "Segment | None" = None

    @property
    def n(self) -> int:
        return len(self.q)


def make_segment(
    kind: str,
    q: np.ndarray,
    rsi_start: np.ndarray,
    *,
    sensor_type: str = "ImFree",
    phase: np.ndarray | None = None,
    s: np.ndarray | None = None,
    laser: np.ndarray | None = None,
    job_id: int | None = None,
    stop_at_end: bool = False,
    reply=None,
    after: np.ndarray | None = None,
) -> Segment:
    """Build a segment: AK = q − rsi_start in degrees for every tick (``sensor_type`` and
    ``reply`` are kept for the signature; the stream formats replies with its own). ``after``:
    the (3, 6) commands the block was checked to follow (without it the stream refuses it)."""
    q = np.ascontiguousarray(q, float)
    n = len(q)
    code = {"transfer": TRANSFER, "stop": STOP, "hold": HOLD}.get(kind, DEPOSIT)
    phase = np.full(n, code, np.uint8) if phase is None else np.asarray(phase, np.uint8)
    s = np.zeros(n) if s is None else np.asarray(s, float)
    laser = np.zeros(n) if laser is None else np.asarray(laser, float)
    ak = np.degrees(q - rsi_start).tolist()
    after = None if after is None else np.array(after, float).reshape(3, 6)
    return Segment(kind, q, phase, s, laser, job_id, ak, stop_at_end, after=after)


class CommandStream:
    """What the reply path plays. Not thread-safe: used from the event loop only."""

    def __init__(
        self,
        hold_q: np.ndarray,
        rsi_start: np.ndarray,
        sensor_type: str = "ImFree",
        on_event: Callable[[str, Segment], None] | None = None,
        loop=None,
        reply=None,
    ):
        self.rsi_start = np.asarray(rsi_start, float)
        self.sensor_type = sensor_type if reply is None else reply.sensor_type
        self.reply = reply
        self.on_event = on_event
        self.loop = loop
        self.pending: deque[Segment] = deque()
        hold = np.asarray(hold_q, float)[None]
        self.current: Segment = make_segment(
            "hold", hold, self.rsi_start, sensor_type=sensor_type, reply=reply, after=np.repeat(hold, 3, axis=0)
        )
        self.index = 1  # samples of `current` already sent
        #: the last reply sent a new sample (index moved on): :meth:`resend` may take it back
        self.advanced = False
        self.sent = 0
        #: the robot held (no reply it could take) for several cycles: send the sample it holds
        #: at until the executor splices a jerk-limited rejoin (:meth:`rejoin`)
        self.frozen = False
        self._ended = True  # the 'end' of the current segment has been announced

    # --- reply path ---------------------------------------------------------------------------
    def next_sample(self) -> tuple[Segment, int]:
        """The segment and sample index to send for this packet (advances the stream)."""
        seg = self.current
        i = self.index
        self.advanced = False
        if self.frozen:
            self.sent += 1
            if i < 1:  # holding at the command before the segment (see :meth:`freeze`)
                return seg.hold_before or self._hold_before(seg), 0
            return seg, i - 1
        if i >= seg.n:
            if not self._ended:
                self._ended = True
                self._notify("end", seg)
            if self.pending:
                seg = self.current = self.pending.popleft()
                self._ended = False
                i = 0
                self._notify("start", seg)
            else:
                self.index = seg.n
                self.sent += 1
                return seg, seg.n - 1  # hold the last command
        self.index = i + 1
        self.advanced = True
        self.sent += 1
        if i == seg.n - 1 and not self.pending:
            self._notify("last", seg)
        return seg, i

    def datagram(self, ipoc: int) -> tuple[bytes, Segment, int]:
        """The ``<Sen>`` datagram for the packet ``ipoc``, with the segment and index sent."""
        seg, i = self.next_sample()
        stop = seg.stop_at_end and i == seg.n - 1
        if self.reply is not None:  # the configured receive elements (layla_kuka.rsi_config)
            return self.reply.format(ipoc, seg.ak[i], laser=float(seg.laser[i]), stop=stop), seg, i
        msg = format_sen(ipoc, seg.ak[i], self.sensor_type, stop=stop, extra={"Laser": "%.4f" % seg.laser[i]})
        return msg, seg, i

    def resend(self) -> bool:
        """The robot did not take our last reply (it came late): send its sample again. Only if
        that reply advanced the stream: a reply sent while frozen, or holding at the end,
        repeated the sample the robot holds at, so there is nothing to take back (stepping back
        there would send the robot backwards). A segment's first sample is taken back too (the
        index goes to 0): the robot then holds at the command the segment was checked to follow
        (``after[-1]``, the segment before's last), and sample 0 is what it takes next — a late
        reply at a join or a splice never skips a sample. True if a sample is resent."""
        if self.frozen or not self.advanced or self.index < 1:
            return False
        self.index -= 1
        self.advanced = False
        return True

    def held_command(self) -> np.ndarray:
        """The last command the robot took (6,), rad: sample ``index − 1`` of the current
        segment, or before its first sample (index 0, after a :meth:`resend` at a join) the
        command it follows, ``after[-1]``. While frozen, what the robot holds at."""
        cur = self.current
        if self.index >= 1:
            return cur.q[min(self.index, cur.n) - 1]
        return cur.after[-1] if cur.after is not None else cur.q[0]

    def freeze(self) -> int:
        """Hold at the last sample the robot took (after :meth:`resend`, ``index − 1``; −1: the
        command before the segment, :meth:`held_command`) and report ``held`` (the executor
        plans the rejoin); returns that sample's index."""
        if not self.frozen:
            self.frozen = True
            self._notify("held", self.current)
        return self.index - 1

    def unfreeze(self) -> None:
        """Go on with the current segment from where it was frozen (nothing moves there)."""
        self.frozen = False

    def rejoin(self, seg_id: int, at: int, tail: Segment) -> None:
        """Replace the frozen current segment's samples from ``at`` on by ``tail`` (same segment:
        its id, so its start/end and records stay one course) and unfreeze. ``tail`` must have
        been checked after the robot's own view of the hold — the held command
        (:meth:`held_command`: sample ``at − 1``, or at ``at`` = 0 the command the segment
        follows) three times — and must end where the segment ended (what is queued behind
        still follows it)."""
        cur = self.current
        if not self.frozen or cur.id != seg_id or at != self.index or at < 0:
            raise UncheckedBlock(f"no hold at sample {at} of segment {seg_id} to rejoin from")
        held = np.repeat(self.held_command()[None], 3, axis=0)
        if tail.after is None or not np.array_equal(tail.after, held) or not np.array_equal(tail.q[-1], cur.q[-1]):
            raise UncheckedBlock(f"rejoin of segment {seg_id} was not checked after the hold at sample {at - 1}")
        self.current = Segment(
            cur.kind,
            np.concatenate((cur.q[:at], tail.q)),
            np.concatenate((cur.phase[:at], tail.phase)),
            np.concatenate((cur.s[:at], tail.s)),
            np.concatenate((cur.laser[:at], tail.laser)),
            cur.job_id,
            cur.ak[:at] + tail.ak,
            cur.stop_at_end,
            cur.id,
            # from a hold before the first sample the robot's history is the hold itself
            after=cur.after if at else tail.after,
            hold_before=cur.hold_before if at else self._hold_before(tail),
        )
        self.frozen = False

    def _hold_before(self, seg: Segment) -> Segment:
        """``seg.hold_before``, made now if it was not when ``seg`` entered the stream."""
        if seg.hold_before is None:
            q = (seg.after[-1] if seg.after is not None else seg.q[0])[None]
            seg.hold_before = make_segment("hold", q, self.rsi_start, job_id=seg.job_id, after=np.repeat(q, 3, axis=0))
        return seg.hold_before

    def _notify(self, what: str, seg: Segment) -> None:
        if self.on_event is not None:
            if self.loop is not None:
                self.loop.call_soon(self.on_event, what, seg)
            else:
                self.on_event(what, seg)

    # --- control (event loop, between packets) ------------------------------------------------
    def last_command(self) -> np.ndarray:
        """The last command that will be sent once everything queued has played, rad."""
        seg = self.pending[-1] if self.pending else self.current
        return seg.q[-1]

    def history(self) -> np.ndarray:
        """The last three commands sent (3, 6), oldest first (repeats at the stream start)."""
        return self.history_before(min(self.index, self.current.n))

    def history_before(self, at: int, rows: int = 3) -> np.ndarray:
        """The ``rows`` commands (rows, 6), oldest first, streamed before sample ``at`` of the
        current segment (0 ≤ at ≤ n; rows ≤ 3 + at): its own earlier samples after what it was
        checked to follow."""
        return _tail(self.current, at, rows)

    def tail_history(self) -> np.ndarray:
        """The last three commands of everything queued (3, 6): what a new segment continues."""
        seg = self.pending[-1] if self.pending else self.current
        return _tail(seg, seg.n)

    def follows(self, seg: Segment) -> bool:
        """Whether ``seg`` was checked to follow exactly what is queued now."""
        return seg.after is not None and np.array_equal(seg.after, self.tail_history())

    def append(self, seg: Segment) -> None:
        """Queue ``seg`` after everything queued. Raises :class:`UncheckedBlock` unless it was
        checked to follow exactly the commands it will follow (:meth:`follows`)."""
        if not self.follows(seg):
            raise UncheckedBlock(
                f"{seg.kind} segment {seg.id} was not checked against the commands it would follow; not streamed"
            )
        self._hold_before(seg)
        self.pending.append(seg)

    def idle(self) -> bool:
        """Nothing queued and the current segment played out (holding)."""
        return not self.pending and self.index >= self.current.n

    def drop_pending(self) -> list[Segment]:
        """Remove every queued segment that has not started; returns them."""
        out = list(self.pending)
        self.pending.clear()
        return out

    def replace_rest(self, at: int, seg: Segment) -> None:
        """Play ``seg`` instead of the current segment's samples from index ``at`` on (used to
        splice a stop into a running segment): samples ``0 … at−1`` are kept, then ``seg``; the
        queued segments are dropped. ``at`` must not be sent yet (``at ≥ index``) and ``seg``
        must have been checked to follow samples ``at−3 … at−1`` (:meth:`history_before`),
        else :class:`UncheckedBlock` is raised and nothing changes. While frozen, ``at`` is the
        index and ``seg`` must start from the rest at :meth:`held_command`; frozen before the
        first sample (index 0) the segment keeps none of its samples and ``seg`` follows the
        command it followed."""
        cur = self.current
        if self.frozen:  # the robot stands still at the held command: only a block from that rest
            if not (
                at == self.index
                and seg.after is not None
                and np.array_equal(seg.after, np.repeat(self.held_command()[None], 3, axis=0))
            ):
                raise UncheckedBlock(
                    f"{seg.kind} segment {seg.id} was not checked from the rest the robot holds "
                    f"at (sample {self.index - 1}); not spliced"
                )
        elif not self.index <= at <= cur.n or at < 1:
            raise UncheckedBlock(f"cannot splice at sample {at}: samples up to {self.index - 1} of {cur.n} are sent")
        elif seg.after is None or not np.array_equal(seg.after, self.history_before(at)):
            raise UncheckedBlock(
                f"{seg.kind} segment {seg.id} was not checked against samples "
                f"{at - 3}…{at - 1} it would follow; not spliced"
            )
        cut = Segment(
            cur.kind,
            cur.q[:at],
            cur.phase[:at],
            cur.s[:at],
            cur.laser[:at],
            cur.job_id,
            cur.ak[:at],
            False,
            cur.id,
            after=cur.after,
            hold_before=cur.hold_before,
        )
        self.current = cut
        self.frozen = False
        self._ended = self.index >= cut.n and self._ended
        self.pending.clear()
        self._hold_before(seg)
        self.pending.append(seg)


def _tail(seg: Segment, upto: int, rows: int = 3) -> np.ndarray:
    """The ``rows`` commands (rows, 6) before sample ``upto`` of ``seg``: its samples after
    ``seg.after`` (the three commands it follows)."""
    before = seg.after if seg.after is not None else np.repeat(seg.q[:1], 3, axis=0)
    out = seg.q[max(upto - rows, 0) : upto]
    if len(out) < rows:
        out = np.concatenate((before[3 - (rows - len(out)) :], out))
    return out
