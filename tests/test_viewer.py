"""`layla view`: the 3D viewer (viser) for planned playback, live following and recorded replay.

The scene is checked on the server (viser's scene graph: robot links, TCP frame, mold, course
and path nodes, states) and in a real browser: headless Chromium, driven over the DevTools
protocol (a websocket; no extra package), loads the page from the viewer on loopback with every
other host unresolvable, and its screenshot must show the rendered cell (not blank, the orange
robot in it). Live mode runs against ``layla demo`` (emulator + planner + daemon).

``viser`` is a dependency of the project (imported plainly). The browser tests need Chromium
(``apt-get install chromium``): without it they skip, and the short summary says so — except
where ``LAYLA_REQUIRE_BROWSER=1`` (set by ``.ci/run``), where a missing Chromium fails them.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import viser  # noqa: F401  (a hard dependency: its absence is an error, not a skip)

from cli.common import resolve_laminate
from layla_tools.viewer import LiveFollower, Playback, ViewerApp
from layla_tools.viewer_timeline import build_planned, build_record, trail_segments
from layla_tools.viewer_scene import ROBOT_COLOR, STATE_COLORS, rotation_wxyz, speed_colors
from layla_planner.cell import load_cell

ROOT = Path(__file__).resolve().parents[1]
DEMO = resolve_laminate("demo")


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        p = shutil.which(name)
        if p:
            return p
    return None


#: CI (``.ci/run``) requires the browser tests to run: there a missing Chromium is a failure.
REQUIRE_BROWSER = os.environ.get("LAYLA_REQUIRE_BROWSER", "") not in ("", "0")
_NO_CHROMIUM = "Chromium not installed (apt-get install chromium): the 3D viewer's browser tests did not run"
needs_chromium = pytest.mark.skipif(chromium_path() is None and not REQUIRE_BROWSER, reason=_NO_CHROMIUM)


def wait_for(pred, timeout: float, what: str, period: float = 0.1):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


# --------------------------------------------------------------------------------------------------
# headless Chromium over the DevTools protocol
# --------------------------------------------------------------------------------------------------
class Chromium:
    """Headless Chromium (niced, own process group) with one page, driven over CDP."""

    def __init__(self, work: Path, size: tuple[int, int] = (960, 640)) -> None:
        from websockets.sync.client import connect

        profile = work / "chromium-profile"
        profile.mkdir(parents=True, exist_ok=True)
        (profile / "DevToolsActivePort").unlink(missing_ok=True)
        self.log = open(work / "chromium.log", "w")
        args = [
            chromium_path(),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--enable-unsafe-swiftshader",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-extensions",
            f"--user-data-dir={profile}",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            f"--window-size={size[0]},{size[1]}",
            # nothing but loopback resolves: the page must not need the internet
            "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
            "about:blank",
        ]
        nice = shutil.which("nice")
        self.proc = subprocess.Popen(
            ([nice, "-n", "10"] if nice else []) + args,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            port_file = profile / "DevToolsActivePort"
            wait_for(lambda: port_file.exists() and port_file.read_text().strip(), 30, "Chromium's DevTools port")
            port = int(port_file.read_text().split()[0])
            targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10))
            page = next(t for t in targets if t["type"] == "page")
            self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30)
        except BaseException:
            self.close()
            raise
        self._id = 0
        self.requests: list[str] = []
        """URL of every request the page made (events seen while waiting for replies)."""
        self.call("Network.enable")
        self.call("Page.enable")
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": False},
        )

    def call(self, method: str, params: dict | None = None, timeout: float = 90.0) -> dict:
        self._id += 1
        my = self._id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params or {}}))
        t_end = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, t_end - time.monotonic())))
            if msg.get("method") == "Network.requestWillBeSent":
                self.requests.append(msg["params"]["request"]["url"])
            if msg.get("id") == my:
                if "error" in msg:
                    raise RuntimeError(f"CDP {method}: {msg['error']}")
                return msg.get("result", {})

    def goto(self, url: str) -> None:
        self.call("Page.navigate", {"url": url})

    def eval(self, expression: str):
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        return r.get("result", {}).get("value")

    def text(self) -> str:
        return self.eval("document.body ? document.body.innerText : ''") or ""

    def screenshot(self, path: Path) -> np.ndarray:
        from PIL import Image

        data = base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])
        path.write_bytes(data)
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        try:  # renderer/GPU helpers left in the group
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self.log.close()


@pytest.fixture
def browser(tmp_path):
    if chromium_path() is None:  # only reached when LAYLA_REQUIRE_BROWSER is set
        pytest.fail(f"{_NO_CHROMIUM}, and LAYLA_REQUIRE_BROWSER=1 requires them", pytrace=False)
    b = Chromium(tmp_path)
    yield b
    b.close()


def robot_pixels(img: np.ndarray) -> float:
    """Fraction of the 3D view's pixels in the robot's orange (shaded: red well above green above
    blue), leaving out the control panel (right) and the notification (top left), orange too."""
    h, w, _ = img.shape
    view = np.ones((h, w), bool)
    view[:, w - 350 :] = False
    view[:170, :330] = False
    r, g, b = (img[..., i].astype(int) for i in range(3))
    orange = (r > 140) & (r - g > 35) & (g - b > 15) & (r - b > 80)
    return float(np.mean(orange[view]))


def check_rendered(
    browser: Chromium, app: ViewerApp, shot: Path, settle: float = 2.0, robot: bool = True
) -> np.ndarray:
    """Open the viewer, wait for the client to connect and draw; the screenshot must show the cell
    (``robot``: the arm in it; the view opens framed on the laminate, where it may not be)."""
    browser.goto(app.url)
    wait_for(lambda: app.server.get_clients(), 90, "the browser to connect to the viewer")
    # the 3D canvas is there and shown (viser fades it in while image-based lighting loads)
    wait_for(
        lambda: (
            browser.eval(
                "(() => { const cs = Array.from(document.querySelectorAll('canvas'));"
                " if (!cs.length) return '0';"
                " const c = cs.reduce((a, b) => a.width * a.height >= b.width * b.height ? a : b);"
                " return c.width > 0 ? getComputedStyle(c).opacity : '0'; })()"
            )
            == "1"
        ),
        90,
        "the 3D canvas to be shown",
        period=0.5,
    )
    time.sleep(settle)
    img = browser.screenshot(shot)
    assert img.shape == (640, 960, 3)
    # not blank: many colours, a good part of the picture is not background
    flat = img.reshape(-1, 3)
    bg = np.median(flat, axis=0)
    not_bg = float(np.mean(np.abs(flat.astype(int) - bg).sum(axis=1) > 30))
    assert not_bg > 0.05, f"screenshot {shot} is (nearly) blank: {not_bg:.1%} differs from the background"
    assert len(np.unique(flat // 8, axis=0)) > 100, f"screenshot {shot} has hardly any colours"
    if robot:
        assert robot_pixels(img) > 0.01, f"the robot is not in the screenshot {shot}"
    text = browser.text()
    assert "LayLa" in text, text[:500]
    local = ("http://127.0.0.1:", "ws://127.0.0.1:", "data:", "blob:", "about:")
    assert browser.requests and all(u.startswith(local) for u in browser.requests), browser.requests
    return img


def expect_cell_nodes(app: ViewerApp) -> None:
    for name in [
        "/floor",
        "/robot",
        "/robot/base_link",
        "/robot/tool0",
        "/robot/tool0/tcp",
        "/robot/tool0/tool",
        "/robot/tool0/tcp/laser",
        "/laminate",
        "/laminate/mold",
        "/table",
        *(f"/robot/link_{i}" for i in range(1, 7)),
        *(f"/robot/link_{i}/visual0" for i in range(1, 7)),
    ]:
        assert app.has_node(name), f"scene has no node {name}"


# --------------------------------------------------------------------------------------------------
# pieces
# --------------------------------------------------------------------------------------------------
def test_helpers():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90° about z
    assert np.allclose(rotation_wxyz(R), [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    for R in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        w, x, y, z = rotation_wxyz(R)
        from scipy.spatial.transform import Rotation

        assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), R)
    c = speed_colors(np.array([0.0, 0.05, 0.1, 1.0]), 0.1)
    assert c.dtype == np.uint8 and c.shape == (4, 3)
    assert tuple(c[0]) == (68, 1, 84) and tuple(c[2]) == tuple(c[3]) == (253, 231, 37)


def test_planned_scenario_and_failed_courses():
    """Every course of the layers is drawn; rejected ones are failed (red) with the reason, not a crash."""
    from layla_planner.laminate import index_laminate

    cell = load_cell(None)
    path = resolve_laminate("ExampleAndreFlat")
    sc = build_planned(cell, path, courses=[1, 2, 3])  # layers 2 and 4 have a (not repaired) export defect
    failed = [it for it in sc.items if it.state == "failed"]
    ok = [it for it in sc.items if it.state == "planned"]
    assert failed and ok
    assert {it.key[1] for it in failed} == {2, 4} and {it.key[1] for it in ok} == {1, 3}
    assert all("export defect: columns sorted independently" in it.reason for it in failed)
    assert all(it.start < 0 for it in failed) and all(0 <= it.start < it.end for it in ok)
    assert len(sc.courses) == len(index_laminate(path))  # every course of the layers shown
    tl = sc.timeline
    assert tl.q.shape == (tl.n, 6) and tl.tcp.shape == (tl.n, 3)
    # course ticks are the planner's 4 ms trajectory; the TCP lays at the planned speed
    for it in ok[:3]:
        dep = np.flatnonzero(tl.phase[it.start : it.end + 1] == 1) + it.start
        v = tl.speed[dep[5:-5]]
        assert abs(np.median(v) - it.speed) < 0.01 * it.speed
    seg, col, end = trail_segments(tl, sc.v_scale)
    assert len(seg) == len(col) == len(end) and np.all(np.diff(end) >= 0)


@needs_chromium
def test_planned_playback_in_browser(browser, tmp_path):
    cell = load_cell(None)
    sc = build_planned(cell, DEMO, layer=3)
    assert [it.state for it in sc.items] == ["planned"] * 3
    app = ViewerApp(cell, port=0)
    try:
        assert app.url.startswith("http://127.0.0.1:")
        pb = Playback(app, sc, speed_factor=4.0)
        app.start(pb)
        assert app.ready.wait(20)
        expect_cell_nodes(app)
        for it in sc.items:
            assert app.has_node(app.courses.node(it.key)), it.label
            assert app.has_node(app.courses.path_node(it.key) + "/approach")
            assert app.has_node(app.courses.path_node(it.key) + "/retract")
        assert app.has_node("/laminate/courses/demo/L3/C5")
        assert pb.t == 0.0  # the clock waits for the first browser
        check_rendered(browser, app, tmp_path / "planned.png", robot=False)  # framed on the laminate
        assert robot_pixels(frame(browser, app, "whole cell", tmp_path / "planned-cell.png")) > 0.01
        # it plays: the robot moved, the trail grows, courses go laying → done
        wait_for(lambda: pb.t > 8.0, 60, "playback to advance")
        assert app.has_node("/trail/0") and app.trail.n_shown > 0
        first = sc.items[0]
        wait_for(lambda: app.courses.states[first.key] == "done", 60, "the first course to be laid")
        assert not np.allclose(app.robot.q, cell.home())
        # pause and seek back: the trail is rebuilt from the start
        pb.toggle()
        assert not pb.playing
        pb.seek(0.0)
        wait_for(
            lambda: app.trail.n_shown == 0 and app.courses.states[first.key] == "queued", 10, "the seek to the start"
        )
    finally:
        app.stop()


def mold_pixels(img: np.ndarray) -> float:
    """Fraction of the 3D view's pixels in the mold plate's tan (shaded), control panel left out."""
    h, w, _ = img.shape
    view = np.ones((h, w), bool)
    view[:, w - 350 :] = False
    r, g, b = (img[..., i].astype(int) for i in range(3))
    tan = (r > 80) & (r - g > 4) & (r - g < 45) & (g - b > 12) & (r - b > 25) & (r - b < 100)
    return float(np.mean(tan[view]))


def click(browser: Chromium, label: str) -> None:
    """Click the page's button labelled ``label``."""
    found = browser.eval(
        "(() => { const b = [...document.querySelectorAll('button')].find(x => x.innerText.trim() === "
        + json.dumps(label)
        + "); if (!b) return false; b.click(); return true; })()"
    )
    assert found, f"no button {label!r} on the page"


def frame(browser: Chromium, app: ViewerApp, framing: str, shot: Path) -> np.ndarray:
    """Press the Frame button ``framing``; once the browser's camera is there, its screenshot."""
    (client,) = app.server.get_clients().values()
    click(browser, framing)
    want, target = app.camera_pose(framing, float(client.camera.fov))
    wait_for(
        lambda: (
            np.linalg.norm(np.asarray(client.camera.position) - want) < 0.05
            and np.linalg.norm(np.asarray(client.camera.look_at) - target) < 0.05
        ),
        30,
        f"the camera to frame the {framing}",
    )
    time.sleep(2.0)
    return browser.screenshot(shot)


@needs_chromium
def test_the_view_opens_on_the_laminate_and_a_button_frames_the_whole_cell(browser, tmp_path):
    """Issue 17: the tows filled about 1 % of the screen. Now the initial camera frames the
    laminate's courses (its mold plate fills much of the picture); "whole cell" shows the arm."""
    from layla_tools.viewer import FRAMINGS
    from layla_tools.viewer_scene import CAMERA_FOV

    cell = load_cell(None)
    sc = build_planned(cell, DEMO, layer=3)
    app = ViewerApp(cell, port=0)
    try:
        app.start(Playback(app, sc, playing=False))
        # the camera sees every waypoint, the laminate's extent filling most of the view's height
        pos, look = (np.asarray(app.server.initial_camera.position), np.asarray(app.server.initial_camera.look_at))
        axis = (look - pos) / np.linalg.norm(look - pos)
        pts = app.laminate_points()
        ang = np.arccos(np.clip(((pts - pos) / np.linalg.norm(pts - pos, axis=1)[:, None]) @ axis, -1, 1))
        assert ang.max() < CAMERA_FOV / 2
        assert ang.max() > 0.5 * CAMERA_FOV / 2  # not a speck in the middle
        img = check_rendered(browser, app, tmp_path / "laminate.png", robot=False)
        on_laminate = mold_pixels(img)
        assert on_laminate > 0.25, f"the mold plate fills {on_laminate:.1%} of {tmp_path / 'laminate.png'}"
        img = frame(browser, app, FRAMINGS[1], tmp_path / "cell.png")
        assert robot_pixels(img) > 0.01, f"the arm is not in {tmp_path / 'cell.png'}"
        assert mold_pixels(img) < 0.5 * on_laminate, (mold_pixels(img), on_laminate)
        img = frame(browser, app, FRAMINGS[0], tmp_path / "back.png")  # and back
        assert mold_pixels(img) > 0.25
    finally:
        app.stop()


def _write_records(run: Path, cell, source: Path) -> list:
    """A run directory as the daemon writes it, from planned trajectories (act = cmd)."""
    from layla_planner.laminate import index_laminate
    from layla_planner.planner import plan_course

    run.mkdir(parents=True)
    idx = index_laminate(source)
    names = ("approach", "deposit", "retract")
    t0 = 1.7e9
    out = []
    for job, c in enumerate(idx.courses(3)[:2], start=1):
        tr = plan_course(idx.read(3, c), cell).trajectory
        q, ph = tr.q_array().tolist(), tr.phase_array()
        stem = f"L3_C{c}_job{job}"
        with open(run / f"{stem}.csv", "w") as f:
            f.write(
                "t,ipoc,phase,"
                + ",".join(f"cmd_a{i}" for i in range(1, 7))
                + ","
                + ",".join(f"act_a{i}" for i in range(1, 7))
                + ",latency_us\n"
            )
            for k in range(tr.n):
                f.write(
                    f"{k * 0.004!r},{1000 + 4 * k},{names[ph[k]]},"
                    + ",".join(map(repr, q[k]))
                    + ","
                    + ",".join(map(repr, q[k]))
                    + ",80.0\n"
                )
        (run / f"{stem}.json").write_text(
            json.dumps(
                {
                    "job_id": job,
                    "source": str(source),
                    "layer": 3,
                    "course": c,
                    "outcome": "done" if job == 1 else "interrupted",
                    "started": t0 + 10 * job,
                    "planned_speed": tr.info.laydown_speed,
                }
            )
        )
        out.append((c, tr))
    return out


def test_record_replay(tmp_path):
    cell = load_cell(None)
    written = _write_records(tmp_path / "records" / "run-20260101-000000", cell, DEMO)
    sc = build_record(cell, tmp_path / "records")  # the records root: its newest run
    assert [it.key[2] for it in sc.items] == [c for c, _ in written]
    assert [it.state for it in sc.items] == ["done", "interrupted"]
    assert len(sc.courses) == 3  # every course of layer 3 from the laminate named in the records
    for it, (_, tr) in zip(sc.items, written):
        assert np.allclose(sc.timeline.q[it.start : it.end + 1], tr.q_array())
        assert abs(it.length - tr.info.length) < 0.002
    # no planner's report in a record: each course's closest pair is measured on the actual joints
    # (the head not against the mold on the deposit), as the planner reports it for the plan
    from layla_planner.collision import REPORT_RANGE

    assert [b.name for b in sc.collision.boxes] == ["table", "mold"]
    courses = [c for c in sc.closest if c.what != "transfer"]
    assert [c.what for c in courses] == [it.label for it in sc.items]
    for c, (_, tr) in zip(courses, written):
        if tr.info.min_distance is not None and tr.info.min_distance < REPORT_RANGE:
            assert c.distance == pytest.approx(tr.info.min_distance, abs=2e-3), c.text
    app = ViewerApp(cell, port=0)
    try:
        pb = Playback(app, sc, speed_factor=50.0, loop=False)  # plays once: ends in the final states
        pb.started = True  # no browser here
        app.start(pb)
        wait_for(lambda: app.courses.states.get(sc.items[1].key) == "interrupted", 30, "the replay to end")
        assert app.courses.states[sc.items[0].key] == "done"
        not_run = [k for k in sc.courses if k not in {it.key for it in sc.items}]
        assert [app.courses.states[k] for k in not_run] == ["not queued"]
    finally:
        app.stop()


def test_cli(tmp_path):
    """`layla view FILE` prints the URL on loopback and serves the page; usage errors are one line."""
    env = {**os.environ, "LAYLA_DEBUG": ""}
    p = subprocess.Popen(
        [sys.executable, "-m", "cli", "view", "simplePath", "--port", "0", "--duration", "30"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = p.stdout.readline()
        assert line.startswith("layla view: http://127.0.0.1:"), line
        url = line.split()[2]
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "<html" in page.lower() and "viser" in page.lower()
        # the page pulls nothing from elsewhere (the client is one bundled file)
        assert "https://" not in page.split("</head>")[0]
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    r = subprocess.run(
        [sys.executable, "-m", "cli", "view"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2 and "layla: error: give a laminate FILE" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "cli", "view", "--record", str(tmp_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "no course records" in r.stderr


# --------------------------------------------------------------------------------------------------
# live, against the demo cell (emulator + planner + daemon)
# --------------------------------------------------------------------------------------------------
@needs_chromium
@pytest.mark.xdist_group("demo")  # the demo's tests share one (conftest demo_layer3): one worker
def test_live_view_against_demo(browser, tmp_path, demo_layer3):
    demo = demo_layer3.watch()  # the shared demo while it runs (test_report reports it), or one of its own
    work = demo.work
    app = None
    try:
        wait_for(lambda: (work / "cell.toml").exists(), 30, "the demo's cell file")
        time.sleep(0.2)
        demo.note_children()
        cell = load_cell(work / "cell.toml")
        app = ViewerApp(cell, port=0)
        live = LiveFollower(app, cell)
        app.start(live)
        expect_cell_nodes(app)
        # the daemon's status arrives; the demo's three jobs show up as courses of layer 3
        wait_for(lambda: live.n_status > 0, 60, "the daemon's status")
        keys = [(str(DEMO), 3, c) for c in (5, 6, 7)]
        wait_for(lambda: all(k in app.courses.states for k in keys), 60, "the demo's courses")
        for k in keys:
            assert app.has_node(app.courses.node(k))
        wait_for(lambda: all(app.courses.states[k] != "not queued" for k in keys), 30, "the jobs' states")
        # the robot mirrors the actual joints once RSI runs
        wait_for(
            lambda: (
                live.status is not None
                and len(live.status.q_act) == 6
                and app.robot.q is not None
                and not np.allclose(app.robot.q, 0.0)
            ),
            60,
            "joints from the daemon",
        )
        demo.note_children()
        # the robot shown follows the daemon's status (compared as one snapshot: it may be moving)
        wait_for(
            lambda: np.abs(app.robot.q - np.asarray(live.status.q_act)).max() < 0.05,
            20,
            "the shown robot to follow the status",
        )
        check_rendered(browser, app, tmp_path / "live.png", robot=False)  # framed on the laminate
        assert robot_pixels(frame(browser, app, "whole cell", tmp_path / "live-cell.png")) > 0.01
        # a course is being laid or done: coloured so, its planned approach/retract received
        # (laid courses are "done", or "deviated" where the robot held cycles on a loaded machine)
        wait_for(
            lambda: any(app.courses.states[k] in ("laying", "executing", "done", "deviated") for k in keys),
            60,
            "a course being laid",
        )
    finally:
        if app is not None:
            app.stop()
        demo.release()  # a demo of its own is stopped (Ctrl-C); the shared one lays on


def test_state_colours_cover_queue_states():
    from layla_daemon.queue import STATES

    assert set(STATES) <= set(STATE_COLORS)
    assert ROBOT_COLOR == (255, 102, 0)


def test_planned_playback_lays_a_curved_course_on_the_mold_the_daemon_uses():
    """`layla view` re-plans a three-column curved course on the mold reconstructed from its
    file — the course the daemon lays (planner process, client's course data) — not on the
    file's terraced heights: the deposit starts and ends at the same TCP positions."""
    from layla_tools.client import course_data
    from layla_planner import bus
    from layla_planner.cell import default_cell
    from layla_planner.kinematics import fk_tcp
    from layla_planner.messages import CourseSpec, PlanReply, PlanRequest
    from layla_planner.service import PlannerService
    from layla_planner.trajectory import DEPOSIT, decode
    from layla_tools.viewer_timeline import lam_points

    cell = default_cell()
    src = resolve_laminate("demoCurved")
    scenario = build_planned(cell, src, 1, [3])
    (key,) = scenario.paths
    approach, retract = scenario.paths[key]
    (item,) = course_data([CourseSpec(source=str(src), layer=1, course=3)], cell)
    req = PlanRequest(
        job_id=1,
        source=item.source,
        layer=item.layer,
        course=item.course,
        points=item.points,
        normals=item.normals,
        lines=item.lines,
        mold=item.mold,
    )
    reply = bus.unpack(PlannerService(cell).handle(bus.pack(req)), PlanReply)
    assert reply.ok, reply.error
    traj = decode(reply.trajectory)
    assert traj.info.normals_source == "reconstructed" and traj.info.height_correction > 0.5e-3
    dep = np.flatnonzero(traj.phase_array() == DEPOSIT)
    ends = lam_points(
        cell.laminate_matrix(), fk_tcp(cell.robot_model(), traj.q_array()[dep[[0, -1]]], cell.tcp_matrix())[:, :3, 3]
    )
    assert np.abs(approach[-1] - ends[0]).max() < 1e-6 and np.abs(retract[0] - ends[1]).max() < 1e-6


def test_the_arm_is_pinocchios_visual_model_posed_by_the_planners_kinematics():
    """RobotView reads the URDF's visuals through pinocchio (no URDF parser of ours): one node
    per link and visual, sized as the URDF says, and tool0 where the planner's FK puts it."""
    from types import SimpleNamespace

    from layla_planner.kinematics import fk
    from layla_planner.robot import load_robot
    from layla_tools.viewer_scene import RobotView

    class Scene:  # viser's scene API, as far as RobotView uses it
        def __init__(self):
            self.nodes: dict[str, dict] = {}

        def _add(self, kind, name, **kw):
            self.nodes[name] = dict(kind=kind, **kw)
            return SimpleNamespace(wxyz=kw.get("wxyz"), position=kw.get("position"), color=kw.get("color"))

        def __getattr__(self, attr):
            if attr.startswith("add_"):
                return lambda name, **kw: self._add(attr[4:], name, **kw)
            raise AttributeError(attr)

    robot = load_robot()
    scene = Scene()
    view = RobotView(scene, robot, np.eye(4))
    visuals = {n: v for n, v in scene.nodes.items() if "/visual" in n}
    assert len(visuals) == 7 and visuals["/robot/link_2/visual0"]["kind"] == "cylinder"
    assert visuals["/robot/link_2/visual0"]["radius"] == pytest.approx(0.15)
    assert visuals["/robot/link_2/visual0"]["height"] == pytest.approx(1.15)
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = rng.uniform(robot.lower, robot.upper)
        assert np.allclose(view.link_poses(q)["tool0"], fk(robot, q), atol=1e-12)
    view.update(q)
    assert np.allclose(view.frames["tool0"].position, fk(robot, q)[:3, 3])


class _FakeScene:
    """viser's scene API, as far as the scene classes use it: nodes recorded by name."""

    def __init__(self):
        self.nodes: dict[str, dict] = {}
        self.handles: dict[str, object] = {}

    def _add(self, kind, name, *args, **kw):
        from types import SimpleNamespace

        self.nodes[name] = dict(kind=kind, args=args, **kw)
        h = self.handles[name] = SimpleNamespace(**kw)
        return h

    def __getattr__(self, attr):
        if attr.startswith("add_"):
            return lambda name, *args, **kw: self._add(attr[4:], name, *args, **kw)
        raise AttributeError(attr)


def test_the_collision_bodies_and_closest_pairs_are_the_planners():
    """`layla view`'s collision scene (#16): the capsules sit where the planner's kinematics put
    the links (the head capsule starts on tool0's axis at head_start), the boxes are the
    table, the mold and the cell file's obstacle as placed; every course and transfer has its
    closest pair, a course's with the planner's reported pair and distance, and the segment
    drawn between the two points is as long as the distance. A crate put 40 mm beside the head
    on a transfer is that transfer's closest pair."""
    import msgspec

    from layla_planner.cell import Obstacle
    from layla_planner.collision import (
        ARM_CAPSULES,
        CLOSEST_TOL,
        HEAD,
        REPORT_RANGE,
        ROLLER,
        capsule_segments,
        sample_distances,
    )
    from layla_planner.kinematics import fk
    from layla_tools.viewer_scene import CollisionView

    cell = load_cell(None)
    plain = build_planned(cell, DEMO, 1)
    tr = next(c for c in plain.closest if c.what == "transfer" and c.end - c.start > 200)
    k_mid = (tr.start + tr.end) // 2
    cm0 = plain.collision
    h = [c.name for c in cm0.capsules].index(HEAD)
    P0, P1 = capsule_segments(cm0, plain.timeline.q[k_mid])
    mid = 0.5 * (P0[h] + P1[h])
    side = np.cross(P1[h] - P0[h], [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    mold = next(b for b in cm0.boxes if b.name == "mold")
    side *= np.sign(np.dot(side, mid - mold.c))  # away from the laminate
    centre = mid + side * (cm0.capsules[h].radius + 0.04 + 0.05)  # a 0.1 m crate, its face 40 mm off
    crate = Obstacle("crate", [float(x) for x in (*(centre - 0.05), *(centre + 0.05))])
    cell = msgspec.structs.replace(cell, obstacle=[crate])
    sc = build_planned(cell, DEMO, 1)
    cm, tl = sc.collision, sc.timeline
    assert [b.name for b in cm.boxes] == ["table", "mold", "obstacle 'crate'"]
    # one closest pair per course and per transfer, in time order, covering the timeline
    ok = [it for it in sc.items if it.start >= 0]
    assert [c.what for c in sc.closest if c.what != "transfer"] == [it.label for it in ok]
    assert sc.closest[0].start == 0 and sc.closest[-1].end == tl.n - 1
    assert all(b.start == a.end + 1 for a, b in zip(sc.closest, sc.closest[1:]))
    for c in sc.closest:
        assert c.start <= c.tick <= c.end and sc.closest_at(c.tick) is c
        if c.distance > 1e-4:
            assert np.linalg.norm(c.a - c.b) == pytest.approx(c.distance, abs=1e-6)
        if c.what == "transfer":  # measured here: the transfer's closest approach (within CLOSEST_TOL)
            d, _ = sample_distances(cm, tl.q[c.start : c.end + 1])
            assert d.min() < cm.margin + REPORT_RANGE
            assert d.min() - 1e-5 <= c.distance <= d.min() + CLOSEST_TOL
        else:  # the planner's report of the course
            it = next(it for it in ok if it.label == c.what)
            assert c.pair == it.closest[1] and c.distance == pytest.approx(it.closest[0], abs=1e-5)
            assert tl.s[c.tick] == pytest.approx(it.closest[2], abs=1e-9)
    near = [c for c in sc.closest if c.start <= k_mid <= c.end][0]
    assert near.what == "transfer" and near.pair[1] == "obstacle 'crate'"
    assert 0.0 < near.distance <= 0.04 + 1e-6

    scene = _FakeScene()
    view = CollisionView(scene, cm)
    moving = {n: v for n, v in scene.nodes.items() if n.startswith("/collision/moving/")}
    assert len(moving) == len(cm.capsules) == len(ARM_CAPSULES) + 2  # the arm, the head and the roller
    assert cm.capsules[-1].name == ROLLER
    box = scene.nodes["/collision/fixed/obstacle_crate"]
    assert np.allclose(box["position"], centre) and np.allclose(box["dimensions"], 0.1)
    assert np.allclose(scene.nodes["/collision/fixed/table"]["dimensions"], 2 * cm.boxes[0].h)
    assert scene.nodes["/collision"]["visible"] is False  # off by default
    view.update(tl.q[k_mid])  # hidden: not posed
    assert "wxyz" not in vars(view.moving[h]) or view.moving[h].wxyz == (1.0, 0.0, 0.0, 0.0)
    view.set_visible(True)
    for k in (k_mid, near.tick, 0):
        view.update(tl.q[k])
        T = fk(cell.robot_model(), tl.q[k])  # tool0, the planner's FK
        hd = view.moving[h]
        from scipy.spatial.transform import Rotation

        w, x, y, z = hd.wxyz
        axis = Rotation.from_quat([x, y, z, w]).as_matrix()[:, 2]
        cap = cm.capsules[h]
        half = 0.5 * float(np.linalg.norm(cap.p1 - cap.p0))
        start = np.asarray(hd.position) - half * axis
        assert np.allclose(start, T[:3, :3] @ [0.0, 0.0, cell.collision.head_start] + T[:3, 3], atol=1e-9)
        assert np.allclose(axis, T[:3, 2], atol=1e-9)  # along tool0's z
    view.show_closest(near)
    seg = view.segment.points[0]
    assert np.linalg.norm(seg[1] - seg[0]) == pytest.approx(near.distance, abs=1e-6)
    assert view.label.text == near.text and "crate" in near.text and view.closest_root.visible
    view.show_closest(None)
    assert view.closest_root.visible is False


def test_playback_shows_the_collision_bodies_and_the_closest_pair_when_asked():
    """In the viewer (a real viser server): the Collision folder's boxes are off by default;
    ticked, the capsules follow the shown tick and the closest pair of the course or transfer
    there is drawn and named; "go to closest approach" jumps to its tick."""
    from layla_planner.collision import capsule_segments
    from layla_tools.viewer_scene import capsule_pose

    cell = load_cell(None)
    sc = build_planned(cell, DEMO, 1)
    app = ViewerApp(cell, port=0)
    try:
        pb = Playback(app, sc, playing=False)
        g = pb.collision_gui
        assert g["bodies"].value is False and g["closest"].value is False
        assert app.has_node("/collision/moving/head") and app.has_node("/collision/fixed/mold")
        course = next(c for c in sc.closest if c.what != "transfer")
        k = (course.start + course.end) // 2
        pb.show(k)
        assert not app.collision.root.visible and not app.collision.closest_root.visible
        g["bodies"].value = True
        g["closest"].value = True
        app.collision.set_visible(True)  # what the checkbox's callback does in a browser
        pb.show(k + 1)
        P0, P1 = capsule_segments(sc.collision, sc.timeline.q[k + 1])
        for hd, p0, p1 in zip(app.collision.moving, P0, P1):
            w, p = capsule_pose(p0, p1)
            assert np.allclose(hd.position, p) and np.allclose(hd.wxyz, w)
        assert app.collision.closest is course and app.collision.closest_root.visible
        assert g["md"].content.startswith(f"closest {course.what}: ")
        pb.go_to_closest()
        assert pb._seek == pytest.approx(course.tick * sc.timeline.dt)
    finally:
        app.stop()
