"""The daemon's command plane: payload checks, operator token, bus and file abuse, planner
outcomes, cancel. Real daemon and planner processes, the RSI emulator over real UDP, real Zenoh
(:class:`layla_tools.localcell.Cell`); unit tests of the pure checks at the top.

Lateness is judged by what the robot saw: the emulator's per-tick log (its ``late`` flag where
the daemon's reply was late), in the window of the abuse compared with an equal window before it.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

from layla_daemon import commands as C
from layla_daemon.auth import PROTECTED_VERBS, ensure_token, read_token, TokenError
from layla_tools.localcell import Cell
from layla_daemon.queue import LAID_STATES
from layla_planner import bus
from layla_planner.messages import (
    VERSION,
    CancelRequest,
    Command,
    CommandReply,
    CourseData,
    Empty,
    EnqueueRequest,
    PlanReply,
    ResetRequest,
    Status,
)

REPO = Path(__file__).resolve().parents[1]
TOKEN = "0123456789abcdef0123456789abcdef"


def course_item(n: int = 5, x0: float = 0.0) -> CourseData:
    p = np.column_stack([np.linspace(x0, x0 + 0.2, n), np.zeros(n), np.zeros(n)])
    return CourseData(
        source="/x/a.txt",
        layer=1,
        course=1,
        points=p.astype("<f8").tobytes(),
        lines=np.arange(1, n + 1, dtype="<i8").tobytes(),
    )


# --- unit: payload checks ------------------------------------------------------------------------


def test_payloads_are_checked_before_anything_runs():
    ok = msgspec.msgpack.encode(Command(token=TOKEN))
    assert C.decode_command("abort", ok, TOKEN).token == TOKEN
    for verb in sorted(PROTECTED_VERBS - {"enqueue"}):
        with pytest.raises(C.Refused, match="not a valid"):
            C.decode_command(verb, b"\x00\xffgarbage", TOKEN)
        with pytest.raises(C.Refused, match="not a valid"):  # another message: unknown fields
            C.decode_command(verb, bus.pack(Status(cell="x")), TOKEN)
        with pytest.raises(C.Refused, match="version 99"):
            C.decode_command(verb, bus.pack(Command(version=99, token=TOKEN)), TOKEN)
        with pytest.raises(C.Refused, match="none was sent"):
            C.decode_command(verb, bus.pack(Command()), TOKEN)
        with pytest.raises(C.Refused, match="wrong operator token"):
            C.decode_command(verb, bus.pack(Command(token="f" * 32)), TOKEN)
    # the open verbs need no token but still a valid message of this version
    assert C.decode_command("queue", bus.pack(Empty()), TOKEN).version == VERSION
    with pytest.raises(C.Refused, match="version 99"):
        C.decode_command("status", bus.pack(Empty(version=99)), TOKEN)
    with pytest.raises(C.Refused, match="not a valid"):
        C.decode_command("queue", b"", TOKEN)
    with pytest.raises(C.Refused, match="unknown command"):
        C.decode_command("launch", ok, TOKEN)
    # cancel and reset arguments
    with pytest.raises(C.Refused, match="name the jobs"):
        C.decode_command("cancel", bus.pack(CancelRequest(token=TOKEN)), TOKEN)
    with pytest.raises(C.Refused, match="positive"):
        C.decode_command("cancel", bus.pack(CancelRequest(token=TOKEN, ids=[0])), TOKEN)
    assert C.decode_command("reset", bus.pack(ResetRequest(token=TOKEN, fault="x")), TOKEN).fault == "x"


def test_enqueue_courses_are_checked_one_by_one():
    good = course_item()
    req = C.decode_command("enqueue", bus.pack(EnqueueRequest(token=TOKEN, items=[good, good])), TOKEN)
    assert isinstance(req, EnqueueRequest) and len(req.items) == 2 and req.items[0].points == good.points
    # the token is checked before a single course is decoded
    with pytest.raises(C.Refused, match="none was sent"):
        C.decode_command("enqueue", bus.pack(EnqueueRequest(items=[b"\x00"] * 3)), TOKEN)  # type: ignore[list-item]
    bad = {
        "not a multiple of 24": msgspec.structs.replace(good, points=good.points[:-1]),
        "at least 2": msgspec.structs.replace(good, points=good.points[:24], lines=b""),
        "NaN or infinite": msgspec.structs.replace(
            good, points=np.array([[0, 0, 0], [np.inf, 0, 0]], "<f8").tobytes(), lines=b""
        ),
        "normals are": msgspec.structs.replace(good, normals=b"\x00" * 24),
        "lines are": msgspec.structs.replace(good, lines=b"\x00" * 8),
        "mold box": msgspec.structs.replace(good, box=b"\x00" * 8),
        "non-negative": msgspec.structs.replace(good, layer=-1),
    }
    for why, item in bad.items():
        with pytest.raises(C.Refused, match=why) as e:
            C.decode_command("enqueue", bus.pack(EnqueueRequest(token=TOKEN, items=[good, item])), TOKEN)
        assert "course 2" in str(e.value) and "nothing queued" in str(e.value)
    with pytest.raises(C.Refused, match="no courses"):
        C.decode_command("enqueue", bus.pack(EnqueueRequest(token=TOKEN)), TOKEN)
    # a far-off waypoint is a job the planner cannot plan, named by its file line
    far = np.array([[0, 0, 0], [0.1, 0, 0], [1e300, 0, 0]], "<f8").tobytes()
    why = C.far_waypoint(far, np.array([7, 8, 9], "<i8").tobytes())
    assert "line 9" in why and "1e+300" in why
    assert C.far_waypoint(good.points, good.lines) == ""


def test_client_text_is_escaped_and_cut():
    assert C.escape("a\x1b[31mb\nc") == "a\\x1b[31mb\\x0ac"
    assert len(C.escape("x" * 1000, 50)) == 51
    assert C.id_ranges({7, 1, 2, 3}) == "1–3, 7"


def test_token_file_is_made_once_private_and_read_back(tmp_path):
    p = tmp_path / "cell" / "operator.token"
    t = ensure_token(p)
    assert len(t) == 64 and stat.S_IMODE(p.stat().st_mode) == 0o600
    assert ensure_token(p) == t == read_token(p)  # not made again
    with pytest.raises(TokenError, match="has the daemon ever started"):
        read_token(tmp_path / "missing.token")
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(TokenError, match="not a regular file"):
        read_token(tmp_path / "fifo")  # and it did not block


# --- helpers for the real cell -------------------------------------------------------------------


def late_flags(emu) -> np.ndarray:
    """Per tick logged so far (the writer may lag a little): the robot held because the daemon's
    reply was late (``late_cause`` 'sensor'; not the emulator's own host stalls)."""
    return np.array([r["late"] == "1" and r.get("late_cause", "sensor") == "sensor" for r in emu.rows()], bool)


class RobotWindow:
    """Late cycles the robot counted while something ran, against an equal window before it."""

    def __init__(self, emu, baseline_s: float = 1.0):
        self.emu = emu
        time.sleep(baseline_s)
        self.n0 = len(late_flags(emu))

    def close(self, settle_s: float = 1.0) -> tuple[int, int]:
        time.sleep(settle_s)  # the log writer catches up; a late effect would show here too
        flags = late_flags(self.emu)
        n = len(flags) - self.n0
        during = int(flags[self.n0 :].sum())
        before = int(flags[max(0, self.n0 - n) : self.n0].sum())
        return during, before


def no_late_cycles_from(emu, action, attempts: int = 3, margin: int = 2):
    """Run ``action()`` (repeatable) and judge by the robot's late flags whether it delays the
    replies: it does if EVERY attempt shows more than ``margin`` late cycles above the equal
    window before it. Lateness an abuse causes is there every time; the shared test machine's
    own stalls come and go, so one clean attempt clears the daemon. Returns the action's
    results and the (during, before) figures of each attempt."""
    seen, results = [], []
    for _ in range(attempts):
        win = RobotWindow(emu)
        results.append(action())
        seen.append(win.close())
        if seen[-1][0] <= seen[-1][1] + margin:
            return results, seen
    raise AssertionError(f"robot late cycles (during, before) in {attempts} attempts: {seen}")


def wait_executing(c: Cell, jid: int, timeout: float = 60.0) -> None:
    c.wait_for(
        lambda: (s := c.status()).current is not None and s.current.job_id == jid and s.current.phase == "deposit",
        timeout,
        f"job {jid} to be laid",
    )


def laying_a_course(c: Cell):
    """Planner, daemon, robot (logging every tick), the operator's go, and L3 C7 being laid."""
    emu = c.start_all(log=True)
    c.resume()  # the operator's go: the daemon holds after start
    (a,) = c.enqueue([(3, 7)])
    wait_executing(c, a)
    return emu, a


def as_nobody(argv, cwd) -> subprocess.CompletedProcess:
    """Run ``argv`` as the user nobody (root only: the tests run as root here)."""
    env = dict(os.environ, PYTHONPATH=str(REPO), HOME="/tmp")
    return subprocess.run(
        ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", *argv],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


needs_root = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None, reason="needs root and setpriv to act as another user"
)


# --- real cell ---------------------------------------------------------------------------------


def test_garbage_wrong_version_and_tokenless_commands_are_refused(tmp_path):
    """Row: another local user aborted, cancelled, cleared a fault; garbage payloads ran any verb;
    version 99 accepted. Now: every such command is refused, the course is laid to the end, the
    queue is untouched, and the daemon logs who tried."""
    with Cell(tmp_path) as c:
        emu = c.start_all()
        c.resume()  # the operator's go: the daemon holds after start
        (a, b) = c.enqueue([(3, 7), (1, 6)])
        wait_executing(c, a)
        attempts = {
            "garbage": b"\x93\x01\x02garbage",
            "other struct": bus.pack(PlanReply(job_id=a)),
            "version 99": bus.pack(Command(version=99, token=c.token)),
            "no token": bus.pack(Command(client="mallory@here")),
            "wrong token": bus.pack(Command(token="f" * 64)),
        }
        for verb in ("abort", "pause", "resume", "reset", "cancel", "enqueue"):
            for what, payload in attempts.items():
                if verb == "cancel" and what == "no token":
                    payload = bus.pack(CancelRequest(all=True))
                reply = bus.unpack(bus.request(c.session, c.keys.cmd(verb), payload, 10.0), CommandReply)
                assert not reply.ok, (verb, what, reply.message)
                key = {
                    "garbage": "not a valid",
                    "other struct": "not a valid",
                    "version 99": "version 99",
                    "no token": "none was sent",
                    "wrong token": "wrong operator token",
                }[what]
                assert key in reply.message, (verb, what, reply.message)
        # status is open but checks its message too
        with pytest.raises(bus.BusReplyError, match="version 99"):
            bus.call(c.session, c.keys.cmd("status"), Empty(version=99), Status, timeout=5.0)
        assert c.call("queue", Empty()).ok
        st = c.status()
        assert not st.paused, st.message  # no pause, no abort
        jobs = c.wait_final([a, b], 120)
        # laid to the end (a loaded test machine may make it "done with deviations": not the point)
        assert {jobs[a].state, jobs[b].state} <= LAID_STATES, [jobs[a].reason, jobs[b].reason]
        rec = c.record(jobs[a])
        assert rec["outcome"] in LAID_STATES and rec.get("interrupted_at_s") is None
        assert emu.status == "running", emu.stop_reason
        log = (tmp_path / "daemon.log").read_text()
        assert "refused abort from mallory@here" in log and "none was sent" in log
        assert "refused cancel from a client that did not say" in log


@needs_root
def test_another_user_cannot_command_the_cell_nor_read_a_file_it_may_not(tmp_path):
    """Rows: another local user (`nobody`) aborted the cell; enqueue of a root-only file quoted
    its first line. Now the CLI as nobody is refused for want of the token file, and a file it may
    not read is refused without a word of its content."""
    with Cell(tmp_path) as c:
        c.start_daemon()
        shared = Path(tempfile.mkdtemp(prefix="layla-nobody-"))
        try:
            shared.chmod(0o755)
            cell_file = shared / "cell.toml"
            shutil.copy(c.cell_file, cell_file)
            cell_file.chmod(0o644)
            for verb in (["abort"], ["resume"], ["cancel", "--all"], ["reset", "robot-stalled"], ["pause"]):
                r = as_nobody([sys.executable, "-m", "cli", *verb, "--cell", str(cell_file)], shared)
                assert r.returncode != 0, (verb, r.stdout)
                assert "cannot read the operator token file" in r.stderr and "Permission denied" in r.stderr, r.stderr
            # the open verbs work for everyone
            r = as_nobody([sys.executable, "-m", "cli", "queue", "--cell", str(cell_file)], shared)
            assert r.returncode == 0, r.stderr
            # a root-only laminate: nobody reads it with its own permissions (a token it may read,
            # so that it gets as far as the file)
            tok = shared / "nobody.token"
            tok.write_text(TOKEN + "\n")
            tok.chmod(0o644)
            import msgspec

            from layla_planner.cell import cell_toml, load_cell

            cfg = load_cell(cell_file)
            cell_file.write_text(
                cell_toml(
                    msgspec.structs.replace(cfg, commands=msgspec.structs.replace(cfg.commands, token_file=str(tok)))
                )
            )
            secret = shared / "secret.txt"
            secret.write_text("TOPSECRET-first-line hunter2\n0 0 0\n")
            secret.chmod(0o600)
            r = as_nobody([sys.executable, "-m", "cli", "enqueue", str(secret), "--cell", str(cell_file)], shared)
            assert r.returncode != 0
            assert "TOPSECRET" not in r.stderr + r.stdout and "hunter2" not in r.stderr + r.stdout
            assert "Permission denied" in r.stderr and str(secret) in r.stderr, r.stderr
            # control characters of a name are escaped, never sent to the terminal
            odd = shared / "odd\x1b[2J.txt"
            odd.write_text("Layer 1\nCourse 1\n0 0\n")
            odd.chmod(0o644)
            r = as_nobody([sys.executable, "-m", "cli", "enqueue", str(odd), "--cell", str(cell_file)], shared)
            assert r.returncode != 0 and "\x1b" not in r.stderr and "\\x1b[2J" in r.stderr, r.stderr
        finally:
            shutil.rmtree(shared, ignore_errors=True)
        assert c.jobs() == {}  # nothing reached the queue


def test_enqueue_of_dev_zero_and_fifos_is_refused_at_once_while_a_course_is_laid(tmp_path):
    """Rows: `enqueue /dev/zero` starved the reply path; a FIFO ×4 exhausted the DB threads.
    Now the client refuses what is not a regular file without blocking, the daemon never opens a
    path a client names, and the robot sees no late cycle from it."""
    with Cell(tmp_path) as c:
        emu, a = laying_a_course(c)
        fifos = []
        for k in range(4):
            f = tmp_path / f"fifo{k}"
            os.mkfifo(f)
            fifos.append(str(f))

        def abuse():
            procs = [
                subprocess.Popen(
                    ["nice", "-n", "10", sys.executable, "-m", "cli", "enqueue", path, "--cell", str(c.cell_file)],
                    cwd=tmp_path,
                    env=dict(os.environ, PYTHONPATH=str(REPO)),
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
                for path in ["/dev/zero", *fifos]
            ]
            return [(p.communicate(timeout=60), p.returncode) for p in procs]  # none blocks on its file

        results, seen = no_late_cycles_from(emu, abuse)
        for outs in results:
            assert all(rc != 0 for _, rc in outs)
            assert "/dev/zero: is a character device, not a laminate file" in outs[0][0][1], outs[0][0][1]
            for ((_, err), _), f in zip(outs[1:], fifos):
                assert f"{f}: is a FIFO, not a laminate file" in err, err
        job = c.wait_final([a], 60)[a]
        assert job.state in LAID_STATES, job.reason
        assert len(c.jobs()) == 1
        # the commands still answer at once, the DB threads are free
        assert c.call("queue", Empty()).ok
        assert emu.status == "running", emu.stop_reason


def test_a_100_mb_bus_message_is_refused_undecoded(tmp_path):
    """Row: a 100 MB bus message held the robot 22 cycles mid-deposit. Now it is refused without
    being copied or decoded, the course goes on, the robot sees nothing of it."""
    with Cell(tmp_path) as c:
        emu, a = laying_a_course(c)
        big = b"\x00" * (100 * 2**20)

        def abuse():
            return {
                verb: bus.unpack(bus.request(c.session, c.keys.cmd(verb), big, 60.0), CommandReply)
                for verb in ("enqueue", "abort")
            }

        results, seen = no_late_cycles_from(emu, abuse)
        for replies in results:
            for verb, r in replies.items():
                assert not r.ok and "104857600 bytes refused undecoded" in r.message, (verb, r.message)
        job = c.wait_final([a], 60)[a]
        assert job.state in LAID_STATES, job.reason
        assert emu.status == "running", emu.stop_reason


def test_a_10000_course_enqueue_does_not_delay_the_reply_path(tmp_path):
    """Row: one 10 000-course enqueue held the robot 51 cycles mid-deposit. Now it is decoded
    course by course off the loop and stored in short transactions; the robot sees no late cycle
    from it and the queue holds all 10 000 (then cancelled with one command)."""
    with Cell(tmp_path) as c:
        emu, a = laying_a_course(c)
        from layla_tools.client import send_enqueue

        base = c.course_items([(1, 6), (1, 7), (1, 8), (3, 5), (3, 6)])
        items = [base[k % len(base)] for k in range(10_000)]

        def abuse():
            message, ids = send_enqueue(c.cell, items, 120.0, session=c.session)
            r = c.call("cancel", CancelRequest(all=True), timeout=60.0)
            return message, ids, r

        results, seen = no_late_cycles_from(emu, abuse)
        for message, ids, r in results:
            assert len(ids) == 10_000 and ids == sorted(ids), message
            assert "enqueued 10000 course(s)" in message
            # all but the one or two prepared or laid meanwhile (withdrawn, or refused: being laid)
            assert len(r.ids) >= 9_990 and f"cancelled {len(r.ids)} job(s)" in r.message, r.message
        job = c.wait_final([a], 60)[a]
        assert job.state in LAID_STATES, job.reason
        counts = c.call("queue", Empty()).message
        assert "cancelled" in counts
        assert emu.status == "running", emu.stop_reason


FAR_LAMINATE = """Layer 1

Course 1

0.000000 0.270681 0.000000
0.017631 0.277631 0.000000
1e300 0.280000 0.000000
0.040000 0.287453 0.000000
"""


def test_a_1e300_coordinate_fails_that_job_and_the_queue_goes_on(tmp_path):
    """Row: a 1e300 coordinate was taken for "planner unreachable", retried forever, the queue
    blocked. Now that job fails with the file line and what is wrong; the next one is laid."""
    with Cell(tmp_path) as c:
        emu = c.start_all()
        c.resume()  # the operator's go: the daemon holds after start
        far = tmp_path / "far.txt"
        far.write_text(FAR_LAMINATE)
        (bad,) = c.enqueue([(1, 1)], source=far)
        (good,) = c.enqueue([(1, 6)])
        jobs = c.wait_final([bad, good], 120)
        assert jobs[bad].state == "failed"
        assert "line 7" in jobs[bad].reason and "1e+300" in jobs[bad].reason, jobs[bad].reason
        assert jobs[good].state in LAID_STATES, jobs[good].reason
        assert emu.status == "running", emu.stop_reason
        assert c.status().planner.startswith("ok")


ROGUE = """
import sys, time
import msgspec
from layla_planner import bus
from layla_planner.cell import load_cell
from layla_planner.messages import PlanReply, PlanRequest
from layla_planner.planner import plan_course
from layla_planner.trajectory import encode
cell = load_cell(sys.argv[1])
other = {}
def handle(payload):
    req = bus.unpack(payload, PlanRequest)
    if not other:  # plan the first course it is asked for, answer every request with it
        other["req"] = req
        other["traj"] = plan_course(req.to_course(), cell).trajectory
    t = other["traj"]
    if req.job_id == other["req"].job_id:
        return bus.pack(PlanReply(job_id=req.job_id, digest=req.digest(), ok=True, trajectory=encode(t)))
    mode = sys.argv[2]
    if mode == "replay":  # the reply to the first request, as it was
        return bus.pack(PlanReply(job_id=other["req"].job_id, digest=other["req"].digest(), ok=True,
                                  trajectory=encode(t)))
    # a cleverer rogue: copies the request's job id and digest and relabels the trajectory
    t = msgspec.structs.replace(t, layer=req.layer, course=req.course)
    return bus.pack(PlanReply(job_id=req.job_id, digest=req.digest(), ok=True, trajectory=encode(t)))
with bus.session(cell.zenoh, cell=cell.name, role="planner") as s:
    bus.serve(s, bus.Keys(cell.name).plan, handle)
    print("serving", flush=True)
    time.sleep(300)
"""


@pytest.mark.parametrize("mode", ["replay", "relabel"])
def test_a_rogue_planners_trajectory_of_another_course_is_rejected(tmp_path, mode):
    """Row: a rogue planner's valid trajectory of another course was laid and recorded under the
    requested course. Now the reply must name the request (job id, waypoint digest) and its
    deposit must run along the requested waypoints; the robot lays only the honest one."""
    with Cell(tmp_path) as c:
        c.start_daemon()
        emu = c.start_emulator_process()
        c.resume()  # the operator's go: the daemon holds after start
        script = tmp_path / "rogue.py"
        script.write_text(ROGUE)
        log = open(tmp_path / "rogue.log", "w")
        c.procs["rogue"] = subprocess.Popen(
            [sys.executable, str(script), str(c.cell_file), mode],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        ids = c.enqueue([(3, 7), (3, 5), (1, 6)])
        jobs = c.wait_final(ids, 120)
        assert jobs[ids[0]].state in LAID_STATES, jobs[ids[0]].reason
        for i in ids[1:]:
            assert jobs[i].state == "failed", jobs[i].reason
            assert "trajectory of another course" in jobs[i].reason, jobs[i].reason
            assert jobs[i].record_dir is None  # nothing laid, nothing recorded under it
        assert c.record(jobs[ids[0]])["outcome"] in LAID_STATES
        assert emu.status == "running", emu.stop_reason


def test_cancel_names_what_it_did_and_refuses_a_course_being_laid(tmp_path):
    """`cancel JOB|RANGE`: queued jobs are cancelled, the one being laid is refused with the hint
    to abort (and is laid to the end), unknown ids are named."""
    with Cell(tmp_path) as c:
        emu = c.start_all()
        c.resume()  # the operator's go: the daemon holds after start
        ids = c.enqueue([(3, 7), (1, 6), (1, 7), (1, 8)])
        wait_executing(c, ids[0])
        r = c.call("cancel", CancelRequest(ids=[ids[0]]))
        assert not r.ok and f"job {ids[0]} is being laid: use `layla abort`" in r.message, r.message
        r = c.call("cancel", CancelRequest(ids=[ids[2], ids[3], 999]))
        assert f"cancelled 2 job(s): {ids[2]}–{ids[3]}" in r.message and "no job 999" in r.message, r.message
        assert not r.ok and sorted(r.ids) == [ids[2], ids[3]]
        jobs = c.wait_final(ids, 120)
        assert [jobs[i].state in LAID_STATES for i in ids[:2]] == [True, True], [jobs[i].reason for i in ids]
        assert [jobs[i].state for i in ids[2:]] == ["cancelled", "cancelled"], [jobs[i].reason for i in ids]
        assert all(jobs[i].record_dir is None for i in ids[2:])
        assert emu.status == "running", emu.stop_reason


def test_cancel_of_a_prepared_course_withdraws_it_from_the_stream(tmp_path):
    """Row: `cancel` of a course already prepared: it was laid anyway, the queue said cancelled.
    Now it is withdrawn from the stream: never laid, no record, and the course before it ends."""
    with Cell(tmp_path) as c:
        emu = c.start_all()
        c.resume()  # the operator's go: the daemon holds after start
        a, b = c.enqueue([(3, 7), (1, 6)])
        wait_executing(c, a)
        # b is prepared behind a once the status says so
        c.wait_for(lambda: "next: L1 C6" in c.status().message, 60, "the next course to be prepared")
        r = c.call("cancel", CancelRequest(ids=[b]))
        assert r.ok and "withdrawn from the stream" in r.message, r.message
        jobs = c.wait_final([a, b], 90)
        assert jobs[a].state in LAID_STATES and jobs[b].state == "cancelled", [jobs[a].reason, jobs[b].reason]
        time.sleep(2.0)  # the robot would be on its way to b by now
        st = c.status()
        assert st.current is None and jobs[b].record_dir is None
        assert not (Path(jobs[a].record_dir) / f"L1_C6_job{b}.json").exists()
        assert emu.status == "running", emu.stop_reason


def test_the_daemon_never_opens_a_path_a_client_names(tmp_path):
    """A client on the bus names a FIFO as its course's source: the daemon plans and lays the
    course from the data sent, and never opens the name (opening a FIFO would block for ever)."""
    with Cell(tmp_path) as c:
        emu = c.start_all()
        c.resume()  # the operator's go: the daemon holds after start
        fifo = tmp_path / "trap.fifo"
        os.mkfifo(fifo)
        items = [msgspec.structs.replace(it, source=str(fifo)) for it in c.course_items([(1, 6)])]
        r = c.call("enqueue", EnqueueRequest(items=items))
        assert r.ok, r.message
        job = c.wait_final(r.ids, 40)[r.ids[0]]
        assert job.state in LAID_STATES, job.reason
        assert emu.status == "running", emu.stop_reason


def test_enqueue_without_a_daemon_says_so_before_planning(tmp_path):
    """Row (#17): `enqueue` with no daemon planned first, printed "0.0 s saved", then failed
    after 5 s. Now it asks the daemon first and plans nothing when none answers."""
    from layla_daemon.auth import token_path
    from layla_planner.cell import load_cell
    from layla_tools.processes import free_udp_port, write_cell

    cell_file = tmp_path / "cell.toml"
    write_cell(cell_file, f"nodaemon{os.getpid()}", free_udp_port(), tmp_path / "records", tmp_path / "q.sqlite")
    ensure_token(token_path(load_cell(cell_file)))  # a daemon ran once: the token exists
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "cli", "enqueue", "demo", "--cell", str(cell_file), "--timeout", "1"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1, r.stderr
    assert "no daemon of cell" in r.stderr and "nothing was planned or enqueued" in r.stderr, r.stderr
    assert "saved" not in r.stdout + r.stderr and "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 30
