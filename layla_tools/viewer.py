"""``layla view``: a 3D view of the cell in the browser (viser), for planned, live and recorded motion.

Three sources drive one scene (:mod:`layla_tools.viewer_scene` draws it, and
:mod:`layla_tools.viewer_timeline` builds what is played):

* **planned playback** (:func:`~layla_tools.viewer_timeline.build_planned`, :class:`Playback`):
  plans the selected courses of a laminate file with the cell's configuration, joins them with
  the daemon's jerk-limited transfers (home → course → course … → home) and plays the 4 ms
  trajectory at real speed or faster. Courses the planner rejects are shown red with the reason.
* **recorded replay** (:func:`~layla_tools.viewer_timeline.build_record`, :class:`Playback`):
  the same playback from a run directory of the daemon's records (``L{l}_C{c}_job{id}.csv``,
  the *actual* joints).
* **live** (:class:`LiveFollower`): subscribes to the daemon's status (10 Hz) and the planner's
  trajectories over Zenoh; mirrors the actual joints, colours every course of the laminate's
  layers by its queue state and draws the TCP trail.

The page and all its assets come from the viser package (its client is bundled in the wheel):
nothing is loaded from the internet. The server binds to loopback unless told otherwise.

Threads: the viser server runs its own event loop thread; :class:`ViewerApp` runs one render loop
thread (~30 Hz) that steps the controller; GUI callbacks (viser's thread pool) only set fields
the loop reads. Zenoh callbacks only queue messages. Never fork after :class:`LiveFollower`
opened its session (start processes with subprocess).
"""

from __future__ import annotations

import collections
import contextlib
import io
import math
import re
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from layla_planner.trajectory import PHASES

if TYPE_CHECKING:
    from layla_planner.messages import JobView
from .viewer_scene import (
    CAMERA_FOV,
    STATE_COLORS,
    STATE_LEGEND,
    TRAIL_OFF_COLOR,
    CellView,
    CollisionView,
    CourseView,
    RobotView,
    Trail,
    frame_points,
    polyline_segments,
    speed_colors,
)
from .viewer_timeline import (
    PHASE_TEXT,
    SPEED_SCALE,
    Scenario,
    ViewerError,
    build_planned,
    build_record,
    cell_model,
    lam_points,
    layer_courses,
    phase_paths,
    trail_segments,
)

__all__ = [
    "ViewerApp",
    "Playback",
    "LiveFollower",
    "ViewerError",
    "require_viser",
    "build_planned",
    "build_record",
    "VISER_REQUIREMENT",
]

#: The pip requirement of the viewer (not a dependency of the rest of LayLa).
VISER_REQUIREMENT = "viser>=1.1.1"
FPS = 30.0
#: What the camera can be framed on (the Frame buttons); the first is the initial view.
FRAMINGS = ("laminate", "whole cell")
"""Frames per second of the render loop (robot pose, trail, states sent to the browsers)."""


def require_viser():
    """Import viser or raise :class:`ViewerError` saying how to install it."""
    try:
        import viser
    except ImportError as e:
        raise ViewerError(
            f"layla view needs the Python package 'viser' ({e}); install it with pip install '{VISER_REQUIREMENT}'"
        ) from None
    return viser


# --------------------------------------------------------------------------------------------------
# the application
# --------------------------------------------------------------------------------------------------
class Controller(Protocol):
    """What the render loop drives: :class:`Playback` or :class:`LiveFollower`."""

    def step(self, now: float) -> None:
        """Advance to monotonic time ``now`` (s) and update the scene."""


class ViewerApp:
    """The viser server with the cell scene, and the render loop driving one controller."""

    def __init__(self, cell, host: str = "127.0.0.1", port: int = 8080, verbose: bool = False) -> None:
        viser = require_viser()
        self.cell = cell
        self.robot_model = cell.robot_model()
        try:
            with _quiet(not verbose):  # viser prints a banner with its URL: the CLI prints its own
                self.server = viser.ViserServer(host=host, port=port, label="LayLa", verbose=verbose)
        except OSError as e:
            raise ViewerError(f"cannot serve on {host}:{port}: {e}") from None
        self._verbose = verbose
        self.host = host
        srv = self.server
        srv.gui.configure_theme(show_share_button=False, brand_color=(255, 102, 0), control_width="medium")
        scene = srv.scene
        self.cell_view = CellView(scene, cell.laminate_matrix())
        self.robot = RobotView(scene, self.robot_model, cell.tcp_matrix())
        self.robot.update(cell.home())
        self.courses = CourseView(scene)
        self.trail = Trail(scene)
        self.collision: CollisionView | None = None
        self.header = srv.gui.add_markdown(f"**LayLa** — cell `{cell.name}`")
        self.frame_buttons = srv.gui.add_button_group(
            "Frame", FRAMINGS, hint="point this browser's camera at the laminate, or at the whole cell"
        )
        self.frame_buttons.on_click(lambda ev: self.frame_client(ev.client, ev.target.value))
        self.frame_camera()
        self.controller: Controller | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.ready = threading.Event()
        self.error: BaseException | None = None

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.host
        if host in ("0.0.0.0", "", "::"):
            import socket

            host = socket.gethostname()
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    def set_collision(self, cm) -> CollisionView:
        """Draw the collision model ``cm`` (hidden until asked for), posed at the arm's joints."""
        if self.collision is None:
            self.collision = CollisionView(self.server.scene, cm)
            if self.robot.q is not None:
                self.collision.update(self.robot.q)
        return self.collision

    def pose_arm(self, q: np.ndarray) -> None:
        """The arm (and its collision capsules) at joints ``q`` (6,), rad."""
        self.robot.update(q)
        if self.collision is not None:
            self.collision.update(q)

    def add_collision_gui(self, closest: bool, go_to=None):
        """The "Collision" folder: the bodies' checkbox (off), and with ``closest`` the closest
        pair's checkbox (off) and a button calling ``go_to()`` (jump to its tick)."""
        gui = self.server.gui
        out = {}
        with gui.add_folder("Collision", expand_by_default=False):
            out["bodies"] = gui.add_checkbox(
                "collision bodies", False, hint="the capsules, boxes and mold the planner checks"
            )
            out["bodies"].on_update(lambda ev: self.collision.set_visible(bool(out["bodies"].value)))
            if closest:
                out["closest"] = gui.add_checkbox(
                    "closest pair", False, hint="the two closest points of the course or transfer, and their distance"
                )
                if go_to is not None:
                    out["go"] = gui.add_button("go to closest approach")
                    out["go"].on_click(lambda _: go_to())
                out["md"] = gui.add_markdown("")
        return out

    def has_node(self, name: str) -> bool:
        return self.server.scene.get_handle_by_name(name) is not None

    def show_courses(self, lines: dict[tuple, np.ndarray], state: str) -> None:
        for key, pts in lines.items():
            if key not in self.courses.lines:
                self.courses.add(key, pts, state)
        self.cell_view.set_extent(self.courses.all_points())
        self.frame_camera()

    def laminate_points(self) -> np.ndarray:
        """What framing the laminate shows (robot base frame, m): the courses' waypoints, or the
        mold plate's corners while none is shown."""
        from layla_planner.transforms import apply

        pts = self.courses.all_points()
        if pts is None or len(pts) == 0:
            lo, hi = self.cell_view.bounds
            pts = np.array([[x, y, lo[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        return apply(self.cell.laminate_matrix(), pts)

    def camera_pose(self, framing: str, fov: float = CAMERA_FOV) -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) of a camera framed on ``framing`` (:data:`FRAMINGS`): the laminate
        (its courses filling the view), or the whole cell (the arm as shown, the laminate, and
        the floor under it)."""
        lam = self.laminate_points()
        if framing == FRAMINGS[0]:
            return frame_points(lam, fov)
        if framing != FRAMINGS[1]:
            raise ValueError(f"framing {framing!r} is not one of {FRAMINGS}")
        q = self.robot.q if self.robot.q is not None else self.cell.home()
        arm = np.array([T[:3, 3] for T in self.robot.link_poses(q).values()])
        floor = lam * np.array([1.0, 1.0, 0.0])
        return frame_points(np.vstack([arm, lam, floor]), fov, margin=1.05)

    def frame_camera(self) -> None:
        """Initial camera (for browsers connecting from now on): framed on the laminate."""
        position, look_at = self.camera_pose(FRAMINGS[0])
        self.server.initial_camera.fov = CAMERA_FOV
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.position = tuple(position)

    def frame_client(self, client, framing: str) -> None:
        """Point one browser's camera at ``framing`` (the Frame buttons)."""
        position, look_at = self.camera_pose(framing, float(client.camera.fov))
        with client.atomic():  # position first: viser moves look_at with it, then the target is set
            client.camera.position = tuple(position)
            client.camera.look_at = tuple(look_at)

    def start(self, controller: Controller) -> None:
        """Run ``controller.step(now)`` at ~30 Hz in a thread until :meth:`stop`."""
        self.controller = controller
        self._thread = threading.Thread(target=self._loop, name="layla-view", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        period = 1.0 / FPS
        try:
            while not self._stop.is_set():
                t0 = time.monotonic()
                with self.server.atomic():
                    self.controller.step(t0)
                self.ready.set()
                self._stop.wait(max(0.0, period - (time.monotonic() - t0)))
        except BaseException as e:  # reported by wait()
            self.error = e
            self._stop.set()

    def wait(self, duration: float | None = None) -> None:
        """Block until ``duration`` s passed (forever if None), Ctrl-C, or the loop failed."""
        t_end = math.inf if duration is None else time.monotonic() + duration
        while not self._stop.is_set() and time.monotonic() < t_end:
            self._stop.wait(min(0.5, max(0.0, t_end - time.monotonic())))
        if self.error is not None:
            raise self.error

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self.controller is not None and hasattr(self.controller, "close"):
            self.controller.close()
        with _quiet(not self._verbose):
            self.server.stop()


@contextlib.contextmanager
def _quiet(on: bool):
    """Swallow what viser prints on stdout (its start banner, 'Server stopped')."""
    if not on:
        yield
        return
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _swatch(rgb) -> str:
    r, g, b = rgb
    return (
        f'<span style="display:inline-block;width:0.8em;height:0.8em;margin:0 0.25em 0 0.6em;'
        f'vertical-align:-0.05em;border:1px solid #888;background:rgb({r},{g},{b})"></span>'
    )


def _legend(v_scale: float) -> str:
    """HTML legend of the colours (inline styles only: nothing to fetch)."""
    from .viewer_scene import APPROACH_COLOR, LASER_ON_COLOR, RETRACT_COLOR, SPEED_CMAP

    states = "".join(f"<span style='white-space:nowrap'>{_swatch(STATE_COLORS[s])}{s}</span> " for s in STATE_LEGEND)
    grad = ", ".join(f"rgb({int(r)},{int(g)},{int(b)})" for r, g, b in SPEED_CMAP)
    return (
        f"<div style='font-size:0.85em;line-height:1.7'><b>courses</b>{states}<br>"
        f"<b>planned</b>{_swatch(APPROACH_COLOR)}approach {_swatch(RETRACT_COLOR)}retract<br>"
        f"<b>trail</b> laydown speed 0 <span style='display:inline-block;width:7em;height:0.7em;"
        f"vertical-align:-0.05em;background:linear-gradient(90deg, {grad})'></span> "
        f"{v_scale * 1e3:.0f} mm/s{_swatch(TRAIL_OFF_COLOR)}laser off<br>"
        f"<b>TCP</b>{_swatch(LASER_ON_COLOR)}laser on</div>"
    )


def short_reason(reason: str, n: int = 130) -> str:
    """A planner error without its 'layer L course C: ' prefix, cut to ``n`` characters."""
    text = reason.splitlines()[0] if reason else ""
    if re.match(r"layer -?\d+ course -?\d+: ", text):
        text = text.split(": ", 1)[1]
    return text if len(text) <= n else text[: n - 1] + "…"


class LayerChooser:
    """GUI dropdown choosing whose courses are drawn: the current layer, all, or one layer."""

    def __init__(self, gui, courses: CourseView, default: str) -> None:
        self.courses = courses
        self.mode = default
        self._layers = courses.layers()
        self.dd = gui.add_dropdown("show layers", self._options(), initial_value=default)
        self.dd.on_update(lambda ev: setattr(self, "mode", self.dd.value))

    def _options(self) -> list[str]:
        return ["current", "all"] + [f"layer {n}" for n in self._layers]

    def update(self, current: int | None) -> None:
        layers = self.courses.layers()
        if layers != self._layers:
            self._layers = layers
            self.dd.options = self._options()
        mode = self.mode
        if mode == "all" or (mode == "current" and current is None):
            self.courses.show_layers(None)
        elif mode == "current":
            self.courses.show_layers({current})
        else:
            self.courses.show_layers({int(mode.split()[1])})


class Playback:
    """Plays a :class:`Scenario` (planned or recorded) with play/pause, seek, speed and loop."""

    def __init__(
        self, app: ViewerApp, sc: Scenario, speed_factor: float = 1.0, loop: bool = True, playing: bool = True
    ) -> None:
        self.app, self.sc, self.tl = app, sc, sc.timeline
        self.factor = float(speed_factor)
        self.loop = loop
        self.playing = playing
        self.t = 0.0
        self._last: float | None = None
        self.started = False
        self._layer: int | None = None
        self._seek: float | None = None
        self._slider_t = -1.0
        self._status = ""
        app.show_courses(sc.courses, "not queued")
        for it in sc.items:
            app.courses.set_state(it.key, "failed" if it.state == "failed" else "queued")
        for key, (a, r) in sc.paths.items():
            app.courses.add_paths(key, a, r)
        seg, col, self.seg_end = trail_segments(self.tl, sc.v_scale)
        app.trail.set_segments(seg, col)
        self.k = -1
        if sc.collision is not None:
            app.set_collision(sc.collision)
        self._closest_text = ""
        self._build_gui()

    def _build_gui(self) -> None:
        gui = self.app.server.gui
        self.app.header.content = f"**LayLa** — {self.sc.title}"
        with gui.add_folder("Playback"):
            self.b_play = gui.add_button("Pause" if self.playing else "Play")
            self.b_play.on_click(lambda _: self.toggle())
            self.s_time = gui.add_slider(
                "time (s)", min=0.0, max=max(round(self.tl.duration, 1), 0.1), step=0.1, initial_value=0.0
            )
            self.s_time.on_update(self._on_slider)
            self.n_speed = gui.add_number("speed ×", initial_value=self.factor, min=0.05, max=200.0, step=0.05)
            self.n_speed.on_update(lambda ev: setattr(self, "factor", float(self.n_speed.value)))
            labels = ["—"] + [it.label + (" (failed)" if it.start < 0 else "") for it in self.sc.items]
            self.d_course = gui.add_dropdown("go to course", labels, initial_value="—")
            self.d_course.on_update(self._on_course)
            self.c_loop = gui.add_checkbox("loop", self.loop)
            self.c_loop.on_update(lambda ev: setattr(self, "loop", bool(self.c_loop.value)))
            self.c_trail = gui.add_checkbox("trail", True)
            self.c_trail.on_update(lambda ev: self.app.trail.set_visible(bool(self.c_trail.value)))
            several = len(self.app.courses.layers()) > 1
            self.layers = LayerChooser(gui, self.app.courses, "current" if several else "all")
            self.md = gui.add_markdown("")
        failed = [it for it in self.sc.items if it.state == "failed"]
        if failed or self.sc.notes:
            label = f"Problems ({len(failed)} course{'s' if len(failed) != 1 else ''} failed)" if failed else "Notes"
            with gui.add_folder(label, expand_by_default=False):
                text = "  \n".join(f"**{it.label}** {short_reason(it.reason, 100)}" for it in failed[:30])
                if len(failed) > 30:
                    text += f"  \n… and {len(failed) - 30} more"
                for n in self.sc.notes[:5]:
                    text += f"  \n{n}"
                gui.add_markdown(text)
        self.collision_gui = (
            self.app.add_collision_gui(True, self.go_to_closest) if self.app.collision is not None else {}
        )
        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_html(_legend(self.sc.v_scale))

    # GUI callbacks (viser threads): only set fields
    def go_to_closest(self) -> None:
        """Jump to the tick where the current course or transfer comes closest."""
        c = self.sc.closest_at(max(self.k, 0))
        if c is not None:
            self.playing = False
            self.b_play.label = "Play"
            self.seek(c.tick * self.tl.dt)

    def seek(self, t: float) -> None:
        """Jump to ``t`` s of the timeline (at the next frame)."""
        self._seek = float(min(max(t, 0.0), self.tl.duration))

    def toggle(self) -> None:
        self.playing = not self.playing
        if self.playing and self.t >= self.tl.duration:
            self.seek(0.0)
        self.b_play.label = "Pause" if self.playing else "Play"

    def _on_slider(self, ev) -> None:
        if ev.client is not None:  # a person moved it (our own updates come without a client)
            self.seek(float(self.s_time.value))

    def _on_course(self, ev) -> None:
        if ev.client is None:
            return
        v = self.d_course.value
        for it in self.sc.items:
            if v.startswith(it.label + " ") or v == it.label:
                if it.start >= 0:
                    self.seek(it.start * self.tl.dt)
                break
        self.d_course.value = "—"  # so that choosing the same course again jumps again

    def step(self, now: float) -> None:
        tl = self.tl
        if self._last is None:
            self._last = now
        elapsed, self._last = now - self._last, now
        if self._seek is not None:
            self.t, self._seek = self._seek, None
        elif self.playing and (self.started or self.app.server.get_clients()):
            self.started = True  # the clock starts when the first browser is there
            self.t += elapsed * self.factor
            if self.t > tl.duration:
                if self.loop and tl.duration > 0:
                    self.t = 0.0
                else:
                    self.t = tl.duration
                    self.playing = False
                    self.b_play.label = "Play"
        k = int(min(max(round(self.t / tl.dt), 0), tl.n - 1))
        if k != self.k:
            self.show(k)
        self.layers.update(self._layer)
        if abs(self.t - self._slider_t) >= 0.25 or (not self.playing and self.t != self._slider_t):
            self._slider_t = self.t
            self.s_time.value = round(min(self.t, self.s_time.max), 1)

    def show(self, k: int) -> None:
        tl = self.tl
        self.k = k
        self.app.pose_arm(tl.q[k])
        self._show_closest(k)
        self.app.robot.set_laser(bool(tl.laser[k] > 0))
        self.app.trail.show(int(np.searchsorted(self.seg_end, k, side="right")))
        cur = int(tl.item[k])
        for i, it in enumerate(self.sc.items):
            if it.start < 0:  # failed: stays red
                continue
            if i == cur:
                state = "laying"
            elif k > it.end:
                state = "done" if it.state == "planned" else it.state
            else:
                state = "queued"
            self.app.courses.set_state(it.key, state)
        if cur >= 0:
            self._layer = self.sc.items[cur].key[1]
        elif self._layer is None and self.sc.items:
            self._layer = self.sc.items[0].key[1]
        ph = int(tl.phase[k])
        if cur >= 0:
            it = self.sc.items[cur]
            txt = (
                f"**{it.label}** {PHASE_TEXT[ph]} · s {tl.s[k] * 1e3:6.1f} / {it.length * 1e3:.1f} mm  \n"
                f"TCP {tl.speed[k] * 1e3:5.1f} mm/s · laser {'on' if tl.laser[k] > 0 else 'off'}"
            )
        else:
            txt = "transfer  \n&nbsp;"
        txt += f"  \nt {k * tl.dt:6.1f} / {tl.duration:.1f} s · ×{self.factor:g}"
        if txt != self._status:
            self._status = txt
            self.md.content = txt

    def _show_closest(self, k: int) -> None:
        g = self.collision_gui
        if not g:
            return
        c = self.sc.closest_at(k)
        self.app.collision.show_closest(c if g["closest"].value else None)
        text = "" if c is None else f"closest {c.text} at t {c.tick * self.tl.dt:.2f} s"
        if text != self._closest_text:
            self._closest_text = g["md"].content = text


# --------------------------------------------------------------------------------------------------
# live
# --------------------------------------------------------------------------------------------------
class LiveFollower:
    """Mirrors the daemon: actual joints, course states of every shown layer, TCP trail."""

    QUEUE_PERIOD = 3.0
    DELAY = 0.12
    """The robot is drawn this far behind the newest status (s), interpolating between statuses."""

    def __init__(self, app: ViewerApp, cell, laminates: Sequence[str | Path] = ()) -> None:
        from layla_planner import bus
        from layla_planner.messages import CommandReply, Empty, Status
        from layla_planner.trajectory import decode

        self.app, self.cell = app, cell
        self.bus, self.keys = bus, bus.Keys(cell.name)
        self._Status, self._CommandReply, self._Empty, self._decode = Status, CommandReply, Empty, decode
        self.inbox: collections.deque = collections.deque(maxlen=64)
        self.traj_inbox: collections.deque = collections.deque(maxlen=64)
        self.samples: collections.deque = collections.deque(maxlen=16)
        self.jobs: dict[int, JobView] = {}
        self.indexes: dict[str, object] = {}
        self._shown: set[tuple] = set()
        self.status = None
        self.n_status = 0
        self._trail_prev: tuple[int, np.ndarray, str] | None = None
        self._md_text = ""
        self._closed = threading.Event()
        self.v_scale = SPEED_SCALE * cell.process.laydown_speed
        self._layer: int | None = None
        self._tcp = cell.tcp_matrix()
        self._base_T_lam = cell.laminate_matrix()
        self._build_gui()
        first = None
        for lam in laminates:
            idx = self._index(str(lam))
            if idx is not None:
                first = first or idx
                for layer in idx.layers():
                    self._show_layer(idx.source, layer)
        app.set_collision(cell_model(cell, first, app.robot_model))
        self.session = bus.open_session(cell.zenoh, cell=cell.name, role="client")
        try:
            self.subs = [
                self.session.declare_subscriber(self.keys.status, self._on_status),
                self.session.declare_subscriber(self.keys.trajectories, self._on_trajectory),
            ]
        except Exception:
            bus.close_session(self.session)
            raise
        self._poller = threading.Thread(target=self._poll_queue, name="layla-view-queue", daemon=True)
        self._poller.start()

    def _build_gui(self) -> None:
        gui = self.app.server.gui
        self.app.header.content = f"**LayLa** — live, cell `{self.cell.name}`"
        with gui.add_folder("Live"):
            self.md = gui.add_markdown(f"waiting for the daemon of cell `{self.cell.name}` …")
            self.progress = gui.add_progress_bar(0.0, animated=False)
            self.c_trail = gui.add_checkbox("trail", True)
            self.c_trail.on_update(lambda ev: self.app.trail.set_visible(bool(self.c_trail.value)))
            self.b_clear = gui.add_button("clear trail")
            self.b_clear.on_click(lambda _: setattr(self, "_clear", True))
            self.layer_chooser = LayerChooser(gui, self.app.courses, "all")
        self._clear = False
        self.app.add_collision_gui(False)
        with gui.add_folder("Legend", expand_by_default=False):
            gui.add_html(_legend(self.v_scale))

    # --- zenoh threads: decode and queue only ----------------------------------------------------
    def _on_status(self, sample) -> None:
        try:
            st = self.bus.unpack(sample.payload.to_bytes(), self._Status)
        except Exception:
            return
        self.inbox.append((time.monotonic(), st))

    def _on_trajectory(self, sample) -> None:
        try:
            self.traj_inbox.append(self._decode(sample.payload.to_bytes()))
        except Exception:
            return

    def _poll_queue(self) -> None:
        while not self._closed.is_set():
            try:
                reply = self.bus.call(
                    self.session, self.keys.cmd("queue"), self._Empty(), self._CommandReply, timeout=2.0
                )
                self.inbox.append((time.monotonic(), reply.jobs))
            except Exception:  # daemon not (yet) there: the status stream still works
                pass
            self._closed.wait(self.QUEUE_PERIOD)

    def close(self) -> None:
        self._closed.set()
        for s in getattr(self, "subs", []):
            try:
                s.undeclare()
            except Exception:
                pass
        self._poller.join(3.0)
        self.bus.close_session(self.session)

    # --- laminates -------------------------------------------------------------------------------
    def _index(self, source: str):
        if source not in self.indexes:
            from layla_planner.laminate import LaminateError, index_laminate

            try:
                self.indexes[source] = index_laminate(source)
            except (LaminateError, OSError):
                self.indexes[source] = None
        return self.indexes[source]

    def _show_layer(self, source: str, layer: int) -> None:
        if (source, layer) in self._shown:
            return
        self._shown.add((source, layer))
        idx = self._index(source)
        if idx is None:
            return
        from layla_planner.laminate import LaminateError

        try:
            lines = layer_courses(idx, [layer])
        except LaminateError:
            return
        self.app.show_courses({(source, layer, c): pts for (_, _, c), pts in lines.items()}, "not queued")

    # --- render loop -----------------------------------------------------------------------------
    def step(self, now: float) -> None:
        new_jobs = False
        while self.inbox:
            t, msg = self.inbox.popleft()
            if isinstance(msg, list):
                self._take_jobs(msg)
                new_jobs = True
            else:
                self._on_new_status(t, msg)
                new_jobs = True
        while self.traj_inbox:
            tr = self.traj_inbox.popleft()
            key = (tr.source, tr.layer, tr.course)
            self._show_layer(tr.source, tr.layer)
            q, phase = tr.q_array(), tr.phase_array()
            if key not in self.app.courses.lines:  # laminate not readable here: the planned deposit
                dep = np.flatnonzero(phase == 1)
                if len(dep) > 1:
                    from layla_planner.kinematics import fk_tcp

                    sel = np.unique(np.append(dep[::5], dep[-1]))
                    p = lam_points(self._base_T_lam, fk_tcp(self.app.robot_model, q[sel], self._tcp)[:, :3, 3])
                    self.app.show_courses({key: p}, "ready")
                    new_jobs = True
            a, r = phase_paths(self.app.robot_model, self._tcp, self._base_T_lam, q, phase)
            self.app.courses.add_paths(key, a, r)
        if new_jobs:
            self._update_states()
        if self._clear:
            self._clear = False
            self.app.trail.clear()
            self._trail_prev = None
        q = self._robot_q(now)
        if q is not None:
            self.app.pose_arm(q)
        cur = self.status.current if self.status is not None else None
        if cur is not None:
            self._layer = cur.layer
        self.layer_chooser.update(self._layer)

    def _robot_q(self, now: float):
        if not self.samples:
            return None
        t = now - self.DELAY
        s = self.samples
        if t >= s[-1][0] or len(s) == 1:
            return s[-1][1]
        for (t0, q0), (t1, q1) in zip(list(s)[:-1], list(s)[1:]):
            if t0 <= t <= t1 and t1 > t0:
                if np.abs(q1 - q0).max() > 0.5:  # a jump (restart): do not sweep through it
                    return q1
                return q0 + (q1 - q0) * ((t - t0) / (t1 - t0))
        return s[0][1]

    def _on_new_status(self, t: float, st) -> None:
        from layla_planner.kinematics import fk_tcp

        self.status = st
        self.n_status += 1
        self._take_jobs(st.jobs)
        cur = st.current
        if len(st.q_act) == 6:
            q = np.asarray(st.q_act, float)
            self.samples.append((t, q))
            laying = cur is not None and cur.phase in PHASES
            self.app.robot.set_laser(bool(cur is not None and cur.phase == "deposit"))
            if laying:
                p = fk_tcp(self.app.robot_model, q, self._tcp)[:3, 3]
                prev = self._trail_prev
                if prev is not None and prev[0] == cur.job_id:
                    off = cur.phase != "deposit" or prev[2] != "deposit"
                    c = TRAIL_OFF_COLOR if off else tuple(speed_colors(np.array([cur.measured_speed]), self.v_scale)[0])
                    self.app.trail.append(
                        polyline_segments(np.stack((prev[1], p))), np.broadcast_to(np.array(c, np.uint8), (1, 2, 3))
                    )
                self._trail_prev = (cur.job_id, p, cur.phase)
            else:
                self._trail_prev = None
        self._update_text(st)

    def _take_jobs(self, jobs) -> None:
        for j in jobs:
            old = self.jobs.get(j.id)
            if old is None or j.updated >= old.updated:
                self.jobs[j.id] = j

    def _update_states(self) -> None:
        cur = self.status.current if self.status is not None else None
        latest: dict[tuple, JobView] = {}
        for j in sorted(self.jobs.values(), key=lambda j: j.id):
            latest[(j.source, j.layer, j.course)] = j
        for key, j in latest.items():
            self._show_layer(key[0], key[1])
            state = "laying" if (cur is not None and cur.job_id == j.id) or j.state == "executing" else j.state
            self.app.courses.set_state(key, state)

    def _update_text(self, st) -> None:
        lines = [f"**{st.state}**{' (paused)' if st.paused else ''} · {st.message}"[:200]]
        cur = st.current
        frac = 0.0
        if cur is not None:
            frac = min(max(cur.s / cur.length, 0.0), 1.0) if cur.length > 0 else 0.0
            lines.append(
                f"job {cur.job_id}: **L{cur.layer} C{cur.course}** {cur.phase} · "
                f"s {cur.s * 1e3:.1f} / {cur.length * 1e3:.1f} mm"
            )
            lines.append(f"speed {cur.measured_speed * 1e3:.1f} / {cur.planned_speed * 1e3:.1f} mm/s")
        r = st.rsi
        lines.append(
            f"RSI {'ok' if r.connected else '**DOWN**'} · p99 {r.latency_p99_us:.0f} µs · "
            f"late {r.robot_late} as the robot counted (daemon {r.late_replies}) · gaps {r.ipoc_gaps}"
        )
        q = st.queue
        lines.append("queue: " + (", ".join(f"{k} {v}" for k, v in q.items() if v) or "empty"))
        if st.fault:
            lines.append(f"**FAULT**: {st.fault}"[:300])
        text = "  \n".join(lines)
        if text != self._md_text:
            self._md_text = text
            self.md.content = text
        pct = round(100.0 * frac, 1)
        if self.progress.value != pct:
            self.progress.value = pct
