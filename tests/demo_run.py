"""One plain ``layla demo --layer 3`` (planner, daemon and the emulated robot laying three
courses) shared by the tests that watch a demo live (test_viewer.py) and those that read what a
finished demo left (test_report.py): the conftest's session fixture ``demo_layer3``.

The tests that use it are in the xdist group ``demo``, so they run on one worker and one demo
serves them all, about a minute less than a demo each. Either may come first: a test that wants a
demo still running (:meth:`DemoRun.watch`) gets the shared one only while it runs and nobody took
it yet, otherwise a private demo of its own; one that wants a finished run
(:meth:`DemoRun.finished`) waits for the shared one to end.
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

from layla_tools.processes import demo_argv

ROOT = Path(__file__).resolve().parents[1]
#: A finished demo took ~60 s on a quiet machine; a host at load 13–17 took over 180 s: a demo
#: still running after this is a failed attempt, not the end of the fixture, s.
DEMO_TIMEOUT = 400.0


def _children(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


class DemoProcess:
    """A ``layla demo --plain --layer 3`` running in ``work`` (its output in ``work/demo.out``)
    under the cell name ``name``."""

    def __init__(self, work: Path, name: str, private: bool):
        self.work, self.name, self.private = work, name, private
        self.children: set[int] = set()
        with open(self.out, "w") as out:
            self.proc = subprocess.Popen(
                demo_argv(work, name, "--layer", "3"), cwd=ROOT, stdout=out, stderr=subprocess.STDOUT
            )

    @property
    def out(self) -> Path:
        """The demo's terminal output (next to ``work``: the demo writes only its own files there)."""
        return self.work.parent / f"{self.work.name}.out"

    def note_children(self) -> None:
        """Remember the demo's child processes (the emulator, planner and daemon), to kill any it
        leaves behind."""
        if self.proc.poll() is None:
            self.children.update(_children(self.proc.pid))

    def wait(self, timeout: float) -> int:
        """The demo's exit code; -9 (killed) when it did not end within ``timeout`` s."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            return -9

    def stop(self) -> None:
        """Ctrl-C (the demo stops its processes), a kill after 30 s, then any child it left."""
        self.note_children()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for pid in self.children:  # anything it left (its emulator, planner and daemon use its cell file)
            try:
                if str(self.work) in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace"):
                    os.kill(pid, signal.SIGKILL)
            except (OSError, ProcessLookupError):
                pass

    def release(self) -> None:
        """The end of a watching test: a private demo is stopped; the shared one runs on (to its
        end, for the tests of a finished run)."""
        if self.private:
            self.stop()


class DemoRun:
    """The shared demo, started when the first test asks for it (``tmp_path_factory``: where)."""

    def __init__(self, tmp_path_factory):
        self.factory = tmp_path_factory
        self.n = 0
        self.shared = self._start(private=False)
        self.watched = False
        self.done: DemoProcess | None = None
        self.failure = ""

    def _start(self, private: bool) -> DemoProcess:
        # a name of this process's own: demos of other pytest processes may run side by side
        self.n += 1
        work = self.factory.mktemp("demo") / "run"
        return DemoProcess(work, f"demo-{os.getpid()}-{self.n}", private)

    def watch(self) -> DemoProcess:
        """A demo still running, to watch: the shared one if it runs and no test watched it yet,
        otherwise a private one (:meth:`DemoProcess.release` it at the end)."""
        if not self.watched and self.shared.proc.poll() is None:
            self.watched = True
            return self.shared
        return self._start(private=True)

    def finished(self) -> DemoProcess:
        """The shared demo once it ended well; if it did not, one more attempt (a loaded machine
        may stop the emulated robot with an RSI timeout); the test fails when that one fails too."""
        if self.done is None and not self.failure:
            run = self.shared
            for attempt in range(2):
                if attempt:
                    run = self._start(private=False)
                rc = run.wait(DEMO_TIMEOUT)
                if rc == 0:
                    self.done = run
                    break
            else:
                logs = "\n".join(f"--- {f.name}\n{f.read_text()[-3000:]}" for f in run.work.glob("*.log"))
                out = run.out.read_text()[-3000:] if run.out.exists() else ""
                self.failure = f"layla demo failed ({rc}):\n{out}\n{logs}"
        if self.done is None:
            raise AssertionError(self.failure)
        return self.done

    def close(self) -> None:
        self.shared.stop()
        if self.done is not None:
            self.done.stop()
