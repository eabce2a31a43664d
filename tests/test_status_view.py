"""The live status view (``layla status``), driven headless with Textual's pilot: what it shows
at 80×24, that it says DAEMON SILENT when statuses stop, that its keys send the commands —
through a transport double, and once against a real daemon."""

import asyncio
import io
import re
import threading
import time

from layla_daemon.auth import ensure_token
from layla_planner.cell import default_cell
from layla_planner.messages import CommandReply, CurrentCourse, Event, JobView, LayerLeft, RsiHealth, Status
from layla_tools.client import ClientError
from layla_tools.localcell import Cell
from layla_tools.status_app import StatusApp
from layla_tools.status_view import BusStatusSource, ClientCommands, Seen, fmt_age, plain_lines, speed_text

#: Generous: the suite runs on a loaded 2-core machine; conditions are polled, never slept for.
WAIT = 30.0


def busy_status(phase="deposit", **kw) -> Status:
    """A status in the middle of a deposit, with figures whose digits must all be shown."""
    t0 = time.time()
    cur = CurrentCourse(
        job_id=1234,
        layer=3,
        course=17,
        source="/tmp/part.txt",
        phase=phase,
        s=0.1391234,
        length=0.2735678,
        planned_speed=0.1,
        measured_speed=0.0998765 if phase == "deposit" else 0.024,
        laser=1.0 if phase == "deposit" else 0.0,
        time_left=1.87,
    )
    jobs = [
        JobView(id=1231, source="p", layer=3, course=14, state="done", reason="laid at 100.0 mm/s"),
        JobView(
            id=1232,
            source="p",
            layer=3,
            course=15,
            state="deviated",
            reason="done with deviations: path error 0.81 mm > 0.50 mm at s 112.3 mm (laid at 99.9 mm/s)",
        ),
        JobView(id=1233, source="p", layer=3, course=16, state="failed", reason="IK: A5 singular at s 20.0 mm"),
        JobView(id=1234, source="p", layer=3, course=17, state="executing", reason="streaming to the robot"),
        JobView(id=1235, source="p", layer=3, course=18, state="ready", reason="planned: 274 mm at 0.1000 m/s"),
    ]
    events = [
        Event(time=t0 - 3, kind="course-deviated", job_id=1232, message="L3 C15 deviated: path error 0.81 mm"),
        Event(time=t0 - 2, kind="course-failed", job_id=1233, message="L3 C16 failed: IK"),
        Event(time=t0 - 1, kind="course-started", job_id=1234, message="L3 C17 started"),
    ]
    st = Status(
        time=t0,
        cell="bench-7",
        state="course",
        message="laying L3 C17",
        current=cur,
        layer_left=LayerLeft(source="/tmp/part.txt", layer=3, courses=4, time_left=85.3, estimated=2),
        rsi=RsiHealth(
            connected=True,
            packets=123456,
            latency_p50_us=61.0,
            latency_p99_us=139.4567,
            latency_max_us=812.0,
            robot_late=3,
            late_replies=5,
            ipoc_gaps=2,
            delay=0,
            max_delay=4,
        ),
        queue={"done": 1, "deviated": 1, "failed": 1, "executing": 1, "ready": 1},
        planner="ok",
        jobs=jobs,
        events=events,
    )
    for k, v in kw.items():
        setattr(st, k, v)
    return st


class FakeSource:
    """A status source that answers (the same status, every 20 ms) until told to go silent."""

    def __init__(self, st: Status):
        self.st = st
        self.alive = threading.Event()
        self.alive.set()
        self.calls = 0

    def next(self, timeout):
        self.calls += 1
        if self.alive.is_set():
            time.sleep(0.02)
            return self.st
        time.sleep(timeout)
        return None

    def close(self):
        pass


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def screen_text(app) -> str:
    """What the terminal shows, as text (one line per row)."""
    return "\n".join(strip.text for strip in app.screen._compositor.render_strips())


async def until(pilot, pred, what, timeout=WAIT):
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"{what} not seen within {timeout} s; screen:\n{screen_text(pilot.app)}")
        await pilot.pause(0.05)


def test_fits_80x24_with_every_panel_and_whole_numbers():
    async def main():
        app = StatusApp(FakeSource(busy_status()))
        async with app.run_test(size=(80, 24)) as pilot:
            await until(
                pilot,
                lambda: (
                    "L3 C17 started" in screen_text(app)
                    and "1235" in screen_text(app)
                    and "quit" in screen_text(app).splitlines()[-1]
                ),
                "the whole screen",
            )
            text = screen_text(app)
            lines = text.splitlines()
            assert len(lines) == 24 and all(len(li) <= 80 for li in lines)
            for want in (
                "cell bench-7",
                "updated",
                "job 1234",
                "layer 3 course 17",
                "deposit",
                "139.1 / 273.6 mm",
                "50.9 %",
                "1.9 s left in course",
                "planned 100.0 mm/s",
                "measured 99.9 mm/s",
                "error -0.12 %",
                "laser set-point 100 %",
                "layer 3: 4 courses, ≈1 min 25 s left (2 not planned)",
                "robot-late 3",
                "(daemon 5)",
                "IPOC gaps 2",
                "Delay 0/4",
                "p99 139 µs",
                "queue: done 1, deviated 1, failed 1, executing 1, ready 1",
                "L3 C15",
                "deviated",
                "path error 0.81 mm",
                "failed",
                "IK: A5 singular",
                "course-started",
                "L3 C17 started",
                "pause",
                "resume",
                "abort",
                "quit",
            ):
                assert want in text, f"{want!r} not on the 80×24 screen:\n{text}"
            assert not re.search(r"\d…", text), f"a number is cut:\n{text}"
            # the footer (keys) is the last row: nothing pushed below the screen
            assert "quit" in lines[-1] and "pause" in lines[-1]
        app.redraw()  # a refresh tick racing the shutdown finds no widgets: not an error

    asyncio.run(main())


def test_no_speed_error_during_approach():
    st = busy_status("approach")
    assert "error" not in speed_text(st.current) and "24.0 mm/s" in speed_text(st.current)
    assert "error -0.12 %" in speed_text(busy_status().current)

    async def main():
        app = StatusApp(FakeSource(st))
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: "measured 24.0 mm/s" in screen_text(app), "the approach")
            text = screen_text(app)
            assert "measured 24.0 mm/s" in text and "%" not in text.split("measured 24.0 mm/s")[1].split("\n")[0]
            assert "laser set-point 0 %" in text
            await pilot.press("ctrl+c")  # leaves, as every `layla` command does
            await until(pilot, lambda: app.return_code is not None, "Ctrl-C leaving")

    asyncio.run(main())


def test_daemon_silent_when_statuses_stop_and_the_age_grows():
    async def main():
        clock, src = FakeClock(), FakeSource(busy_status())
        app = StatusApp(src, clock=clock)
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: "updated 0.0 s ago" in screen_text(app), "a fresh status")
            assert "DAEMON SILENT" not in screen_text(app) and "connected" in screen_text(app)
            src.alive.clear()
            calls = src.calls
            await until(pilot, lambda: src.calls > calls + 1, "the reader waiting on the silent source")
            clock.t += 5.0
            await until(pilot, lambda: "DAEMON SILENT" in screen_text(app), "DAEMON SILENT")
            text = screen_text(app)
            assert "no status for 5.0 s" in text and "updated" not in text
            # what was true is no longer claimed: the link and the planner are unknown
            assert "link unknown (daemon silent)" in text and "planner: unknown" in text
            assert "connected" not in text
            clock.t += 37.0
            await until(pilot, lambda: "no status for 42 s" in screen_text(app), "the age growing")
            # the UI answers keys while the source is silent
            await pilot.press("a")
            await until(pilot, lambda: "Abort?" in screen_text(app), "the abort question")
            await pilot.press("n")
            # and it recovers when the daemon answers again
            src.alive.set()
            await until(pilot, lambda: "DAEMON SILENT" not in screen_text(app), "recovery")
            assert "updated 0.0 s ago" in screen_text(app)

    asyncio.run(main())


def test_age_text():
    assert fmt_age(0.04) == "0.0 s" and fmt_age(9.94) == "9.9 s" and fmt_age(42.4) == "42 s"
    assert fmt_age(600) == "10 min"
    s = Seen(busy_status(), 10.0)
    assert not s.silent(11.9) and s.silent(12.1) and Seen().silent(0.0)


class Transport:
    """A test double of :func:`layla_tools.client.call`: records what would be sent."""

    def __init__(self, fail: str = ""):
        self.sent: list[tuple[str, str, str]] = []
        self.fail = fail

    def __call__(self, cell, verb, msg, timeout, session=None):
        self.sent.append((verb, msg.token, msg.client))
        if verb == self.fail:
            raise ClientError(f"{verb} refused: test", status=1)
        return CommandReply(ok=True, message=f"{verb} done (double)")


def _cell_with_token(tmp_path):
    cell = default_cell()
    cell.commands.token_file = str(tmp_path / "token")
    return cell, ensure_token(tmp_path / "token")


def test_keys_send_signed_commands_and_abort_asks_first(tmp_path):
    cell, token = _cell_with_token(tmp_path)
    tr = Transport(fail="resume")

    async def main():
        app = StatusApp(FakeSource(busy_status()), ClientCommands(cell, 2.0, transport=tr))
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: "bench-7" in screen_text(app), "the first status")
            for key, shows in (
                ("p", "> pause: pause done (double)"),
                ("r", "> resume FAILED: resume refused: test"),
                ("a", "Abort?"),
                ("n", "abort: not sent"),
                ("a", "Abort?"),
            ):
                await pilot.press(key)
                await until(pilot, lambda: shows in screen_text(app), f"{shows!r} after {key}")
            assert [v for v, _, _ in tr.sent] == ["pause", "resume"]  # no abort before y
            await pilot.press("y")
            await until(pilot, lambda: "> abort: abort done (double)" in screen_text(app), "the abort answer")
            assert [v for v, _, _ in tr.sent] == ["pause", "resume", "abort"]
            assert all(t == token and c for _, t, c in tr.sent), "commands go signed with the operator token"
            await pilot.press("q")
            await until(pilot, lambda: app.return_code is not None or not app.is_running, "quit")

    asyncio.run(main())
    assert [v for v, _, _ in tr.sent] == ["pause", "resume", "abort"]


def test_plain_lines_say_daemon_silent():
    clock, src = FakeClock(), FakeSource(busy_status())
    lines = plain_lines(src, period=0.0, clock=clock, after=2.0)
    first = next(lines)
    assert "job 1234 L3 C17 deposit" in first and "1.9 s left" in first and "laser 100%" in first
    src.alive.clear()
    clock.t += 3.5
    assert next(lines).startswith("DAEMON SILENT: no status for 3.5 s | last: ")


def test_pause_key_pauses_a_real_daemon(tmp_path):
    with Cell(tmp_path) as c:
        c.start_all()
        c.resume()  # the daemon holds (paused) after start: the operator's go first
        assert not c.status().paused

        async def main():
            src = BusStatusSource(c.cell, session=c.session)
            app = StatusApp(src, ClientCommands(c.cell, 10.0, session=c.session))
            try:
                async with app.run_test(size=(80, 24)) as pilot:
                    await until(pilot, lambda: f"cell {c.name}" in screen_text(app), "the daemon's status")
                    await pilot.press("p")
                    await until(
                        pilot,
                        lambda: "> pause: pausing after the current course" in screen_text(app),
                        "the daemon's answer",
                    )
                    await until(
                        pilot,
                        lambda: "holding: paused by the operator" in screen_text(app),
                        "the paused state in the view",
                    )
            finally:
                src.close()

        asyncio.run(main())
        st = c.status()
        assert st.paused and "paused by the operator" in st.holding_reason


def test_once_snapshot_at_80_columns():
    """`layla status --once` on a terminal (and the demo's view): the same texts, whole numbers,
    the status's time of day rather than an age."""
    from rich.console import Console

    from layla_tools.status_view import render

    st = busy_status()
    con = Console(width=80, record=True, file=io.StringIO())
    con.print(render(st))
    text = con.export_text()
    assert f"at {time.strftime('%H:%M:%S', time.localtime(st.time))}" in text and "updated" not in text
    for want in ("139.1 / 273.6 mm", "error -0.12 %", "IPOC gaps 2", "1235", "L3 C17 started"):
        assert want in text, want
    assert not re.search(r"\d…", text)
