"""The live status view (Textual): the texts of :mod:`layla_tools.status_view` in panels that fit
80×24, refreshed four times a second, and keys that command the cell — p pause, r resume,
a abort (after a confirmation), q quit.

Statuses are read in a worker thread (:meth:`StatusApp.read_statuses`: the source's
``next(timeout)`` with a short timeout), commands are sent in worker threads: the screen never
waits for the daemon, so it can say DAEMON SILENT when the daemon stops answering.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from textual import work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Vertical
from textual.css.query import NoMatches
from textual.screen import ModalScreen
from textual.widgets import Footer, Static

from . import status_view as V

#: Seconds between redraws (the age shown moves on even when no status comes).
REFRESH_PERIOD = 0.25
#: How long one read of the source may wait (s): the worker notices quitting this often.
READ_TIMEOUT = 0.5


class ConfirmAbort(ModalScreen[bool]):
    """Abort only after y (or Enter): a stray a does not stop a course."""

    BINDINGS = [Binding("y,enter", "answer(True)", "abort now"), Binding("n,escape", "answer(False)", "keep laying")]
    DEFAULT_CSS = """
    ConfirmAbort { align: center middle; }
    ConfirmAbort > Static { width: 60; height: auto; border: thick $error; padding: 1 2; background: $panel; }
    """

    def compose(self) -> ComposeResult:
        yield Static(
            "[b]Abort?[/b] The course stops now (decelerating along it, laser off) and is "
            "marked interrupted.\n\n[b]y[/b] abort   [b]n[/b] / Esc keep laying",
            id="question",
        )

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class StatusApp(App):
    """The operator's live view of one cell. ``source``: a :class:`~layla_tools.status_view.StatusSource`;
    ``commands``: a :class:`~layla_tools.status_view.ClientCommands` (None: view only);
    ``clock``: monotonic seconds (tests pass their own); ``duration``: leave after so many seconds."""

    TITLE = "LayLa status"
    ENABLE_COMMAND_PALETTE = False
    CSS = """
    Screen { layout: vertical; }
    #header { height: 1; padding: 0 1; background: $boost; }
    #state { height: 2; padding: 0 1; }
    #rsi { height: 1; padding: 0 1; }
    .panel { border: round $primary; padding: 0 1; }
    #course { height: 6; }
    #queue { height: 8; }
    #events { height: 1fr; min-height: 3; }
    """
    BINDINGS = [
        Binding("p", "send('pause')", "pause"),
        Binding("r", "send('resume')", "resume"),
        Binding("a", "abort", "abort…"),
        Binding("q", "quit", "quit"),
        Binding("ctrl+c", "quit", show=False, priority=True),
    ]  # leave as every `layla` command does

    def __init__(
        self,
        source,
        commands=None,
        *,
        silent_after: float = V.SILENT_AFTER,
        clock: Callable[[], float] = time.monotonic,
        duration: float | None = None,
    ) -> None:
        super().__init__()
        self.source, self.commands, self.silent_after, self.clock = source, commands, silent_after, clock
        self.duration = duration
        self.seen = V.Seen()
        self.last_command = ""
        """The last command's answer, as shown (``> pause: …``)."""

    def compose(self) -> ComposeResult:
        yield Static(id="header")
        yield Static(id="state")
        with Vertical(id="course", classes="panel"):
            yield Static(id="course-text")
        yield Static(id="rsi")
        with Vertical(id="queue", classes="panel"):
            yield Static(id="queue-text")
        with Vertical(id="events", classes="panel"):
            yield Static(id="events-text")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#course").border_title = "course"
        self.query_one("#events").border_title = "last events"
        self.redraw()
        self.set_interval(REFRESH_PERIOD, self.redraw)
        self.read_statuses()
        if self.duration:
            self.set_timer(self.duration, self.action_quit)

    # --- statuses ---------------------------------------------------------------------------------
    @work(thread=True, exclusive=True, group="status")
    def read_statuses(self) -> None:
        """Worker thread: read the source until the app ends; each status goes to the screen."""
        from textual.worker import get_current_worker

        worker = get_current_worker()
        while not worker.is_cancelled:
            try:
                st = self.source.next(timeout=READ_TIMEOUT)
            except Exception as e:  # a broken source is a silent daemon, said once
                self.call_from_thread(self._note, f"status source: {e}")
                time.sleep(READ_TIMEOUT)
                continue
            if st is not None and not worker.is_cancelled:
                self.call_from_thread(self._got, st)

    def _got(self, st) -> None:
        self.seen = V.Seen(st, self.clock())
        self.redraw()

    def _note(self, text: str) -> None:
        self.last_command = text
        self.redraw()

    def redraw(self) -> None:
        try:
            self._redraw()
        except (NoMatches, IndexError):  # a timer or a worker's last status while the app shuts down
            pass

    def _redraw(self) -> None:
        now, st = self.clock(), self.seen.status
        q = self.screen_stack[0].query_one  # the view's screen, also while the abort question is up
        q("#header", Static).update(V.header_text(self.seen, now, self.silent_after))
        q("#state", Static).update(V.state_text(self.seen, now, self.silent_after, self.last_command))
        q("#course-text", Static).update(V.course_text(st, bar_width=40))
        q("#rsi", Static).update(V.rsi_text(self.seen, now, self.silent_after))
        queue = q("#queue")
        queue.border_title = V.queue_title(st)
        # the panels' content heights (0 before the first layout: the defaults of 80×24)
        q("#queue-text", Static).update(
            V.queue_table(st, rows=max(queue.size.height - 1, 1) if queue.size.height else 5)
        )
        events = q("#events")
        q("#events-text", Static).update(V.events_text(st, events.size.height or 3))

    # --- keys -------------------------------------------------------------------------------------
    def action_send(self, verb: str) -> None:
        if self.commands is None:
            self._note("view only: no commands")
            return
        self.last_command = f"> {verb}: sent…"
        self.redraw()
        self._send(verb)

    @work(thread=True, group="commands")
    def _send(self, verb: str) -> None:
        from .client import ClientError

        try:
            text = f"> {verb}: {self.commands.send(verb)}"
        except ClientError as e:
            text = f"> {verb} FAILED: {e}"
        self.call_from_thread(self._note, text)

    def action_abort(self) -> None:
        def answered(yes: bool | None) -> None:
            if yes:
                self.action_send("abort")
            else:
                self._note("> abort: not sent (not confirmed)")

        self.push_screen(ConfirmAbort(), answered)

    async def action_quit(self) -> None:
        self.workers.cancel_group(self, "status")
        self.exit()
