"""The persistent SQLite course queue: states, ordering, persistence, restart, crash safety."""

from __future__ import annotations

import asyncio
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from layla_daemon.queue import RESTART_REASON, STATES, TRANSITIONS, CourseQueue, Job, JobNotFound, QueueError
from layla_planner import trajectory as tr

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def qpath(tmp_path):
    return tmp_path / "cell1" / "queue.sqlite"


@pytest.fixture
def q(qpath):
    with CourseQueue(qpath) as queue:
        yield queue


def to_ready(q: CourseQueue, job_id: int, blob: bytes = b"plan") -> Job:
    q.set_state(job_id, "planning", "planner picked it up")
    q.store_trajectory(job_id, blob)
    return q.set_state(job_id, "ready", "planned")


def sample_trajectory(n: int = 500) -> tr.Trajectory:
    t = np.arange(n) * 0.004
    q = np.column_stack([np.sin(t + k) for k in range(6)])
    return tr.Trajectory.from_arrays(
        q, np.ones(n), t * 0.1, np.full(n, 0.8), source="flat.txt", layer=2, course=3, cell="cell1"
    )


def test_wal_and_synchronous_normal(q, qpath):
    assert q.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert q.db.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
    # another connection sees WAL too (it is a property of the file)
    con = sqlite3.connect(qpath)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    con.close()


def test_enqueue_get_and_fields(q):
    before = time.time()
    jid = q.enqueue("laminates/flat.txt", 2, 5, reversed=True)
    j = q.get(jid)
    assert (j.id, j.source, j.layer, j.course, j.reversed, j.state) == (jid, "laminates/flat.txt", 2, 5, True, "queued")
    assert before <= j.created <= time.time() and j.updated == j.created
    assert j.started is None and j.finished is None and j.interrupted_at_s is None
    assert not j.has_trajectory
    assert q.load_trajectory(jid) is None
    with pytest.raises(JobNotFound, match="no job 999"):
        q.get(999)
    with pytest.raises(QueueError):
        q.enqueue("", 1, 1)
    with pytest.raises(QueueError):
        q.enqueue("a.txt", -1, 1)
    with pytest.raises(QueueError):
        q.enqueue("a.txt", 1, 1.5)  # type: ignore[arg-type]


def test_enqueue_many_is_one_transaction_and_ordered(q):
    ids = q.enqueue_many([("a.txt", 1, 1), ("a.txt", 1, 2, True), {"source": "b.txt", "layer": 2, "course": 1}])
    assert ids == sorted(ids) and len(set(ids)) == 3
    assert [(j.source, j.layer, j.course, j.reversed) for j in q.list()] == [
        ("a.txt", 1, 1, False),
        ("a.txt", 1, 2, True),
        ("b.txt", 2, 1, False),
    ]
    assert [j.position for j in q.list()] == [1, 2, 3]
    # a bad item anywhere means nothing is added
    with pytest.raises(QueueError):
        q.enqueue_many([("c.txt", 1, 1), ("c.txt", "x", 1)])
    assert len(q.list()) == 3
    more = q.enqueue_many([("c.txt", 3, 1)])
    assert q.get(more[0]).position == 4


def test_full_lifecycle_timestamps_and_history(q):
    jid = q.enqueue("a.txt", 1, 1)
    to_ready(q, jid, b"\x01\x02")
    j = q.set_state(jid, "executing", "laying")
    assert j.started is not None and j.finished is None
    j = q.set_state(jid, "done", "laid", record_dir="/records/L1_C1")
    assert j.state == "done" and j.reason == "laid" and j.record_dir == "/records/L1_C1"
    assert j.finished >= j.started
    hist = q.history(jid)
    assert [(h.from_state, h.to_state) for h in hist] == [
        (None, "queued"),
        ("queued", "planning"),
        ("planning", "ready"),
        ("ready", "executing"),
        ("executing", "done"),
    ]
    assert [h.reason for h in hist][-1] == "laid"
    assert all(a.at <= b.at for a, b in zip(hist, hist[1:]))


@pytest.mark.parametrize("src", STATES)
def test_transition_table_is_enforced(qpath, src):
    """Reach every state, then try every target: legal ones pass, the others raise."""
    paths = {
        "queued": [],
        "planning": ["planning"],
        "ready": ["planning", "ready"],
        "executing": ["planning", "ready", "executing"],
        "done": ["planning", "ready", "executing", "done"],
        "deviated": ["planning", "ready", "executing", "deviated"],
        "failed": ["planning", "failed"],
        "interrupted": ["planning", "ready", "executing", "interrupted"],
        "cancelled": ["cancelled"],
    }
    with CourseQueue(qpath) as q:
        for dst in STATES:
            jid = q.enqueue("a.txt", 1, 1)
            for s in paths[src]:
                q.set_state(jid, s)
            assert q.get(jid).state == src
            if dst in TRANSITIONS[src]:
                assert q.set_state(jid, dst, "test").state == dst
            else:
                with pytest.raises(QueueError, match=f"cannot go from {src} to {dst}"):
                    q.set_state(jid, dst)
                assert q.get(jid).state == src  # unchanged
    # the table itself: finals are final, executing never goes back to a pending state
    for s in ("done", "deviated", "failed", "interrupted", "cancelled"):
        assert not TRANSITIONS[s]
    assert TRANSITIONS["executing"] == {"done", "deviated", "failed", "interrupted"}


def test_unknown_state_and_field_raise(q):
    jid = q.enqueue("a.txt", 1, 1)
    with pytest.raises(QueueError, match="unknown job state"):
        q.set_state(jid, "flying")
    with pytest.raises(QueueError, match="cannot set"):
        q.set_state(jid, "planning", state="done")
    assert q.get(jid).state == "queued"
    with pytest.raises(QueueError, match="unknown job state"):
        q.list(["bogus"])


def test_trajectory_blob_round_trip(q):
    traj = sample_trajectory()
    blob = tr.encode(traj)
    jid = q.enqueue("flat.txt", 2, 3)
    with pytest.raises(QueueError, match="only while planning or ready"):
        q.store_trajectory(jid, blob)
    to_ready(q, jid, blob)
    assert q.get(jid).has_trajectory
    back = tr.decode(q.load_trajectory(jid))
    assert back.n == traj.n and back.layer == 2 and back.course == 3
    np.testing.assert_array_equal(back.q_array(), traj.q_array())
    # Job structs never carry the blob
    assert "trajectory" not in Job.__struct_fields__
    # back to queued (re-plan) drops the old plan
    q.set_state(jid, "queued", "start position changed: re-plan")
    assert q.load_trajectory(jid) is None and not q.get(jid).has_trajectory


def test_trajectory_stored_with_transition(q):
    jid = q.enqueue("a.txt", 1, 1)
    q.set_state(jid, "planning")
    q.set_state(jid, "ready", "planned", trajectory=b"abc")
    assert q.load_trajectory(jid) == b"abc"
    with pytest.raises(QueueError, match="must be bytes"):
        q.store_trajectory(jid, "text")  # type: ignore[arg-type]


def test_next_to_plan_and_next_ready_by_position(q):
    a, b, c = q.enqueue_many([("a.txt", 1, 1), ("a.txt", 1, 2), ("a.txt", 1, 3)])
    assert q.next_to_plan().id == a
    assert q.next_ready() is None
    q.set_state(a, "planning")
    assert q.next_to_plan().id == b
    to_ready(q, b)
    # in order: b must not overtake a, which is still being planned
    assert q.next_ready() is None
    assert q.next_ready(in_order=False).id == b
    q.store_trajectory(a, b"p")
    q.set_state(a, "ready")
    assert q.next_ready().id == a
    q.set_state(a, "executing")
    assert q.next_ready().id == b  # the executing one is not pending
    q.set_state(a, "failed", "tracking error")
    assert q.next_ready().id == b
    q.set_state(b, "executing")
    q.set_state(b, "done")
    assert q.next_ready() is None and q.next_to_plan().id == c


def test_list_filters_and_counts(q):
    ids = q.enqueue_many([("a.txt", 1, k) for k in range(1, 6)])
    to_ready(q, ids[1])
    q.set_state(ids[2], "planning")
    q.cancel([ids[4]])
    assert [j.id for j in q.list("queued")] == [ids[0], ids[3]]
    assert [j.id for j in q.list(["ready", "planning"])] == [ids[1], ids[2]]
    c = q.counts()
    assert c == {
        "queued": 2,
        "planning": 1,
        "ready": 1,
        "executing": 0,
        "done": 0,
        "deviated": 0,
        "failed": 0,
        "interrupted": 0,
        "cancelled": 1,
    }


def test_cancel(q):
    ids = q.enqueue_many([("a.txt", 1, k) for k in range(1, 6)])
    to_ready(q, ids[0])
    q.set_state(ids[0], "executing")
    to_ready(q, ids[1])
    with pytest.raises(QueueError, match="executing and cannot be cancelled.*abort"):
        q.cancel([ids[2], ids[0]])
    assert q.get(ids[2]).state == "queued"  # all or nothing
    assert q.cancel(ids[2]) == [ids[2]]
    assert q.get(ids[2]).state == "cancelled" and q.get(ids[2]).finished is not None
    assert q.cancel("all queued") == [ids[1], ids[3], ids[4]]
    assert q.get(ids[0]).state == "executing"
    assert q.counts()["cancelled"] == 4
    with pytest.raises(QueueError):
        q.cancel("everything")
    with pytest.raises(JobNotFound):
        q.cancel([12345])


def test_persistence_across_close_and_reopen(qpath):
    q = CourseQueue(qpath)
    ids = q.enqueue_many([("a.txt", 1, 1), ("a.txt", 1, 2, True)])
    to_ready(q, ids[0], b"blob-1")
    q.close()
    with pytest.raises(QueueError, match="closed"):
        q.list()
    q2 = CourseQueue(qpath)
    jobs = q2.list()
    assert [(j.id, j.state, j.reversed) for j in jobs] == [(ids[0], "ready", False), (ids[1], "queued", True)]
    assert q2.load_trajectory(ids[0]) == b"blob-1"
    new = q2.enqueue("b.txt", 2, 1)
    assert new > ids[1] and q2.get(new).position == 3
    q2.close()


def test_restart_recovery_marks_executing_interrupted_and_never_reruns(qpath):
    q = CourseQueue(qpath)
    a, b, c, d = q.enqueue_many([("a.txt", 1, k) for k in range(1, 5)])
    to_ready(q, a)
    q.set_state(a, "executing", "laying")
    q.set_state(b, "planning")
    to_ready(q, c, b"plan-c")
    # the daemon dies: no close(), the connection is simply dropped
    q._db = None
    q2 = CourseQueue(qpath)
    changed = q2.recover_after_restart()
    assert [(j.id, j.state) for j in changed] == [(a, "interrupted"), (b, "queued")]
    ja = q2.get(a)
    assert ja.reason == RESTART_REASON and ja.finished is not None
    assert q2.get(c).state == "ready" and q2.load_trajectory(c) == b"plan-c"  # no re-plan
    # the interrupted course is never handed out again
    seen = []
    while (j := q2.next_ready()) or (j := q2.next_to_plan()):
        seen.append(j.id)
        if j.state == "queued":
            to_ready(q2, j.id)
        else:
            q2.set_state(j.id, "executing")
            q2.set_state(j.id, "done")
    assert a not in seen and sorted(set(seen)) == [b, c, d]
    with pytest.raises(QueueError):
        q2.set_state(a, "executing")
    assert q2.recover_after_restart() == []  # idempotent
    # re-laying it is explicit: a new job
    again = q2.requeue(a)
    assert again != a and q2.get(again).state == "queued" and q2.get(again).course == 1
    with pytest.raises(QueueError, match="not finished"):
        q2.requeue(again)
    q2.close()


def test_interrupted_at_arc_length(q):
    jid = q.enqueue("a.txt", 1, 1)
    to_ready(q, jid)
    q.set_state(jid, "executing")
    j = q.set_state(jid, "interrupted", "abort by operator", interrupted_at_s=0.4125)
    assert j.interrupted_at_s == 0.4125 and j.reason == "abort by operator"


def test_safe_from_worker_threads(q):
    async def main():
        ids = await asyncio.gather(*(asyncio.to_thread(q.enqueue, "a.txt", 1, k) for k in range(40)))
        await asyncio.gather(*(asyncio.to_thread(q.set_state, i, "planning") for i in ids))
        return ids

    ids = asyncio.run(main())
    assert len(set(ids)) == 40
    assert q.counts()["planning"] == 40
    assert sorted(j.position for j in q.list()) == list(range(1, 41))


CHILD = textwrap.dedent("""
    import sys
    from layla_daemon.queue import CourseQueue
    q = CourseQueue(sys.argv[1])
    blob = bytes(range(256)) * 4096   # 1 MiB per trajectory: commits take a while
    batch = 0
    while True:
        batch += 1
        ids = q.enqueue_many([("big.txt", batch, k) for k in range(20)])
        for i in ids:
            q.set_state(i, "planning")
            q.store_trajectory(i, blob)
            q.set_state(i, "ready", "planned")
        print(batch, flush=True)
""")


def test_killed_mid_write_leaves_last_committed_state(qpath):
    qpath.parent.mkdir(parents=True)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(qpath)], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO
    )
    try:
        done = [int(p.stdout.readline()) for _ in range(3)]
        time.sleep(0.05)  # land somewhere inside a later batch
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        done += [int(x) for x in p.stdout.read().split()]
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == -signal.SIGKILL
    last_reported = done[-1]

    con = sqlite3.connect(qpath)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()
    with CourseQueue(qpath) as q:
        jobs = q.list()
        # enqueue_many is atomic: whole batches only
        assert len(jobs) % 20 == 0
        batches = {j.layer for j in jobs}
        assert batches == set(range(1, len(jobs) // 20 + 1))
        # everything the child reported as finished is there, ready, with its full blob
        for j in jobs:
            if j.layer <= last_reported:
                assert j.state == "ready"
                assert len(q.load_trajectory(j.id)) == 1 << 20
        # and at most the one batch in flight is partial (queued/planning, blob absent or whole)
        assert max(batches) <= last_reported + 1
        for j in jobs:
            blob = q.load_trajectory(j.id)
            assert blob is None or blob == bytes(range(256)) * 4096
        assert q.counts()["ready"] >= 20 * last_reported


#: The schema of queue files written by the first release (user_version 1), verbatim.
SCHEMA_V1 = """
CREATE TABLE jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT, source TEXT NOT NULL, layer INTEGER NOT NULL,
    course INTEGER NOT NULL, reversed INTEGER NOT NULL DEFAULT 0 CHECK (reversed IN (0, 1)),
    state TEXT NOT NULL CHECK (state IN ('queued', 'planning', 'ready', 'executing', 'done', 'failed',
                                         'interrupted', 'cancelled')),
    reason TEXT NOT NULL DEFAULT '', created REAL NOT NULL, updated REAL NOT NULL, started REAL,
    finished REAL, trajectory BLOB, position INTEGER NOT NULL, interrupted_at_s REAL, record_dir TEXT);
CREATE INDEX jobs_state_position ON jobs (state, position);
CREATE TABLE transitions (job_id INTEGER NOT NULL REFERENCES jobs (id), at REAL NOT NULL,
    from_state TEXT, to_state TEXT NOT NULL, reason TEXT NOT NULL DEFAULT '');
CREATE INDEX transitions_job ON transitions (job_id);
"""


def test_migrates_a_version_1_file_keeping_every_row(qpath):
    """A queue file of the first release opens: its rows, ids, trajectories and history are kept,
    the id sequence goes on after the highest id ever given, and the new state ``deviated`` is
    accepted (the old CHECK constraint refused it)."""
    qpath.parent.mkdir(parents=True)
    con = sqlite3.connect(qpath)
    con.executescript(SCHEMA_V1)
    for i, state in enumerate(("queued", "ready", "executing", "done", "cancelled"), start=1):
        con.execute(
            "INSERT INTO jobs (source, layer, course, state, reason, created, updated, position, "
            "trajectory) VALUES ('a.txt', 1, ?, ?, 'old', 1.0, 2.0, ?, ?)",
            (i, state, i, b"plan" if state == "ready" else None),
        )
        con.execute("INSERT INTO transitions VALUES (?, 1.0, NULL, ?, 'old')", (i, state))
    con.execute(
        "INSERT INTO jobs (source, layer, course, state, created, updated, position) "
        "VALUES ('a.txt', 9, 9, 'queued', 1, 1, 9)"
    )
    con.execute("DELETE FROM jobs WHERE layer = 9")  # the sequence is ahead of the rows
    con.execute("PRAGMA user_version=1")
    con.commit()
    with pytest.raises(sqlite3.IntegrityError):  # what the old file refuses
        con.execute("UPDATE jobs SET state = 'deviated' WHERE id = 3")
    con.close()

    with CourseQueue(qpath) as q:
        assert q.migrated_from == 1
        jobs = q.list()
        assert [(j.id, j.course, j.state, j.reason) for j in jobs] == [
            (1, 1, "queued", "old"),
            (2, 2, "ready", "old"),
            (3, 3, "executing", "old"),
            (4, 4, "done", "old"),
            (5, 5, "cancelled", "old"),
        ]
        assert q.load_trajectory(2) == b"plan"
        assert [h.to_state for h in q.history(4)] == ["done"]
        assert q.set_state(3, "deviated", "speed outside ±1 %").state == "deviated"
        assert q.enqueue("b.txt", 1, 1) == 7  # not 6: id 6 was given once
        assert q.counts()["deviated"] == 1
        assert q.db.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        assert q.db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    with CourseQueue(qpath) as q:  # reopening does not migrate again
        assert q.migrated_from is None
        assert q.get(3).state == "deviated"
        assert sqlite3.connect(qpath).execute("PRAGMA user_version").fetchone()[0] >= 2


def test_newer_schema_is_refused(qpath):
    qpath.parent.mkdir(parents=True)
    con = sqlite3.connect(qpath)
    con.execute("PRAGMA user_version=999")
    con.close()
    with pytest.raises(QueueError, match="newer than this LayLa"):
        CourseQueue(qpath)


def test_job_states_are_one_typed_definition_on_the_wire_and_in_the_store(tmp_path):
    """The queue stores, and the daemon sends, :class:`JobState` members; a client decodes them
    back to members, and a state no one defined is refused at the wire, not shown."""
    import msgspec

    from layla_planner.messages import FINAL_STATES, JobState, JobView

    q = CourseQueue(tmp_path / "q.db")
    jid = q.enqueue("lam.txt", 1, 2)
    q.set_state(jid, "planning", "test")
    got = q.get(jid)
    assert got.state is JobState.PLANNING
    assert [t.to_state for t in q.history(jid)] == [JobState.QUEUED, JobState.PLANNING]
    wire = msgspec.msgpack.encode(JobView(id=1, source="x", layer=1, course=2, state=got.state))
    assert msgspec.msgpack.decode(wire, type=JobView).state is JobState.PLANNING
    bogus = msgspec.msgpack.encode({"id": 1, "source": "x", "layer": 1, "course": 2, "state": "laid-ish"})
    with pytest.raises(msgspec.ValidationError, match="state"):
        msgspec.msgpack.decode(bogus, type=JobView)
    assert set(STATES) - FINAL_STATES == {"queued", "planning", "ready", "executing"}


def test_layer_run_is_the_rest_of_the_layer_in_execution_order(q):
    """``layer_run``: the pending jobs from the first, while they are of one layer (read in
    chunks: a chunk boundary changes nothing), not the same layer's jobs after another layer."""
    ids = q.enqueue_many([("a.txt", 1, c) for c in range(1, 8)] + [("a.txt", 2, 1), ("a.txt", 1, 9)])
    q.set_state(ids[0], "cancelled", "operator")
    to_ready(q, ids[1])
    for chunk in (1, 2, 3, 256):
        run = q.layer_run(chunk=chunk)
        assert [j.id for j in run] == ids[1:7], chunk
        assert run[0].has_trajectory and not run[1].has_trajectory
    assert [j.id for j in q.layer_run("a.txt", 1, chunk=4)] == ids[1:7]
    assert q.layer_run("a.txt", 2) == [] and q.layer_run("b.txt", 1) == []
    q.cancel(ids[1:7])
    assert [j.id for j in q.layer_run()] == [ids[7]]
    q.cancel([ids[7], ids[8]])
    assert q.layer_run() == []
