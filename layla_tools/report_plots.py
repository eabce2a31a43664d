"""PNG figures of a course report (matplotlib, headless: the Agg canvas, no pyplot state).

Each ``plot_*`` function takes a :class:`~layla_tools.report.CourseReport` (its ``series``)
and a file path, draws one figure and writes it; :func:`plot_course` writes all of a course's
figures into a directory and returns their file names by kind. matplotlib is an optional
dependency (``pip install layla[report]``): importing this module without it raises
``ImportError``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .report import AXES, CourseReport

DPI = 110
C_PLAN, C_CMD, C_ACT, C_WP = "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728"


def _figure(w: float, h: float, rows: int = 1, cols: int = 1, margins: dict | None = None, **kw):
    """A figure with fixed margins (a layout engine would triple the drawing time)."""
    fig = Figure(figsize=(w, h), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    m = {"left": 0.8 / w, "right": 1 - 0.3 / w, "bottom": 0.55 / h, "top": 1 - 0.4 / h, "hspace": 0.25, "wspace": 0.2}
    m.update(margins or {})
    fig.subplots_adjust(**m)
    return fig, axes


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    return path


def _title(r: CourseReport) -> str:
    return f"{r.name} L{r.layer} C{r.course} (job {r.job_id})"


def _nice(x: float) -> float:
    """1, 2 or 5 × 10ᵏ not above x."""
    if not x > 0 or not math.isfinite(x):
        return 1.0
    e = 10 ** math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * e <= x:
            return m * e
    return e


def _events(ax, r: CourseReport, x: np.ndarray, scale: float = 1.0) -> None:
    """Shade the stretches disturbed by RSI events (late replies, lost packets)."""
    s = r.series
    dis = s["deposit"] & ~s["quiet"]
    if not dis.any():
        return
    idx = np.flatnonzero(dis)
    starts = idx[np.concatenate(([True], np.diff(idx) > 1))]
    ends = idx[np.concatenate((np.diff(idx) > 1, [True]))]
    for i, (a, b) in enumerate(zip(starts, ends)):
        ax.axvspan(x[a] * scale, x[b] * scale, color="0.85", zorder=0, label="RSI event" if i == 0 else None)


def plot_top(r: CourseReport, path: Path) -> Path:
    """Top view: waypoints, fitted course, executed path (and its deviation exaggerated)."""
    s = r.series
    fig, ax = _figure(8, 6)
    ax = ax[0, 0]
    c = s["curve"] * 1e3
    ax.plot(c[:, 0], c[:, 1], "-", color=C_PLAN, lw=1.2, label="fitted course")
    w = s["waypoints"] * 1e3
    ax.plot(w[:, 0], w[:, 1], "o", ms=3, mfc="none", color=C_WP, label="waypoints")
    dep = s["deposit"]
    pa = s["p_aligned"][dep] * 1e3
    pc = s["p_cmd"][dep] * 1e3
    ax.plot(pa[:, 0], pa[:, 1], "-", color=C_ACT, lw=0.8, label="executed (FK of actual joints)")
    if len(pa) > 2:
        # the cross-track part of the deviation from the commanded point, magnified
        d = pa - pc
        tan = np.gradient(pc, axis=0)
        tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
        d -= np.sum(d * tan, axis=1, keepdims=True) * tan
        dev = np.linalg.norm(d, axis=1)
        extent = float(np.ptp(c[:, :2], axis=0).max()) or 1.0
        k = _nice(0.04 * extent / max(float(np.nanmax(dev)), 1e-9))
        if k > 1:
            ex = pc + k * d
            ax.plot(
                ex[:, 0], ex[:, 1], "-", color=C_CMD, lw=0.7, alpha=0.8, label=f"executed, cross-track deviation ×{k:g}"
            )
        ax.plot(pa[0, 0], pa[0, 1], ">", color="k", ms=6, label="deposit start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm, laminate frame)")
    ax.set_ylabel("y (mm)")
    f = r.figures
    ax.set_title(
        f"{_title(r)} — top view; path error mean {f['path_error_mean'] * 1e3:.4f} mm, "
        f"max {f['path_error_max'] * 1e3:.4f} mm",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def plot_path_error(r: CourseReport, path: Path) -> Path:
    """Path and tracking error along the arc length."""
    s = r.series
    f = r.figures
    fig, ax = _figure(10, 4.5)
    ax = ax[0, 0]
    x = s["s"] * 1e3
    dep = s["deposit"]
    _events(ax, r, s["s"], 1e3)
    ax.plot(x[dep], s["path_error"][dep] * 1e3, "-", color=C_ACT, lw=0.9, label="executed vs fitted course")
    ax.plot(
        x[dep],
        s["tracking_error"][dep] * 1e3,
        "-",
        color=C_CMD,
        lw=0.7,
        alpha=0.8,
        label=f"executed vs commanded, {f['delay'] * 1e3:.1f} ms delay removed",
    )
    ax.plot(x[dep], s["command_path_error"][dep] * 1e3, "-", color=C_PLAN, lw=0.7, label="commanded vs fitted course")
    if len(s["waypoint_s"]):
        ax.plot(
            s["waypoint_s"] * 1e3,
            s["waypoint_error"] * 1e3,
            "o",
            ms=3,
            mfc="none",
            color=C_WP,
            label="waypoints vs executed path",
        )
    ax.set_xlabel("arc length (mm)")
    ax.set_ylabel("error (mm)")
    ax.set_title(
        f"{_title(r)} — path error on the deposit: max {f['path_error_max'] * 1e3:.4f}, mean "
        f"{f['path_error_mean'] * 1e3:.4f}, p95 {f['path_error_p95'] * 1e3:.4f} mm",
        fontsize=9,
    )
    top = np.nanmax(np.concatenate([s["path_error"][dep], s["waypoint_error"], [1e-6]])) * 1e3
    tr = s["tracking_error"][dep]
    if np.isfinite(tr).any():
        top = max(top, float(np.nanpercentile(tr, 99)) * 1e3)
    ax.set_ylim(0, top * 1.15)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)


def plot_speed(r: CourseReport, path: Path) -> Path:
    """Laydown speed planned / commanded / measured and the error along the arc length."""
    s = r.series
    f = r.figures
    fig, axs = _figure(10, 6.5, 2, 1, sharex=True, margins={"hspace": 0.18})
    x = s["s"] * 1e3
    dep = s["deposit"]
    v = f["planned_speed"] * 1e3
    ax = axs[0, 0]
    _events(ax, r, s["s"], 1e3)
    ax.axhspan(v * 0.99, v * 1.01, color=C_PLAN, alpha=0.08, label="±1 %")
    ax.plot(x[dep], s["v_plan"][dep] * 1e3, "-", color=C_PLAN, lw=1.2, label="planned")
    ax.plot(x[dep], s["v_cmd"][dep] * 1e3, "-", color=C_CMD, lw=0.8, label="commanded")
    ax.plot(x[dep], s["v_meas"][dep] * 1e3, "-", color=C_ACT, lw=0.8, label="measured (Kalman)")
    ax.set_ylabel("laydown speed (mm/s)")
    vm = s["v_meas"][dep]
    if np.isfinite(vm).any():
        lo, hi = np.nanpercentile(vm * 1e3, [0.5, 99.5])
        ax.set_ylim(min(lo, v * 0.985) - 0.2, max(hi, v * 1.015) + 0.2)
    ax.set_title(
        f"{_title(r)} — laydown speed: within ±1 % on {f['speed_within_1pct'] * 100:.1f} %, ±0.5 % on "
        f"{f['speed_within_05pct'] * 100:.1f} % of the deposit",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right", ncol=5)
    ax = axs[1, 0]
    _events(ax, r, s["s"], 1e3)
    ax.axhspan(-0.01 * v, 0.01 * v, color=C_PLAN, alpha=0.08)
    ax.axhspan(-0.005 * v, 0.005 * v, color=C_PLAN, alpha=0.12)
    ax.plot(x[dep], s["speed_error"][dep] * 1e3, "-", color=C_ACT, lw=0.8, label="measured − planned")
    ax.set_xlabel("arc length (mm)")
    ax.set_ylabel("speed error (mm/s)")
    ax.set_title(
        f"error max {f['speed_error_max'] * 1e3:.2f} mm/s, mean {f['speed_error_mean'] * 1e3:.3f} mm/s "
        f"(without RSI events: max {f['speed_error_max_quiet'] * 1e3:.2f} mm/s); bands ±0.5 % and ±1 %",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_laser(r: CourseReport, path: Path) -> Path:
    """Planned laser power vs the power the measured speed needs; energy-per-length error."""
    s = r.series
    f = r.figures
    fig, axs = _figure(10, 6, 2, 1, sharex=True, margins={"hspace": 0.18})
    x = s["s"] * 1e3
    dep = s["deposit"]
    ax = axs[0, 0]
    ax.plot(x[dep], s["laser"][dep], "-", color=C_PLAN, lw=1.0, label="laser power at the TCP (as streamed)")
    ax.plot(
        x[dep],
        s["laser_implied"][dep],
        "-",
        color=C_ACT,
        lw=0.8,
        label="power for the design line energy at the measured speed",
    )
    ax.set_ylabel("power (fraction of nominal)")
    ax.set_title(
        f"{_title(r)} — laser (constant line energy); the laser leads the TCP by {f['laser_lead'] * 1e3:.2f} mm",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower center")
    ax = axs[1, 0]
    _events(ax, r, s["s"], 1e3)
    ax.plot(x[dep], s["energy_error"][dep] * 100, "-", color=C_CMD, lw=0.8)
    ax.set_ylabel("energy per length error (%)")
    ax.set_xlabel("arc length (mm)")
    e = s["energy_error"][dep] * 100
    fin = e[np.isfinite(e)]
    if fin.size:
        lo, hi = np.percentile(fin, [1, 99])
        pad = max(hi - lo, 0.5) * 0.3
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_title(
        f"energy per length error (interior) max {f['energy_error_max'] * 100:.2f} %, mean "
        f"{f['energy_error_mean'] * 100:.3f} %; the end {f['laser_lead'] * 1e3:.2f} mm gets no laser",
        fontsize=9,
    )
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_joints(r: CourseReport, path: Path, kind: str) -> Path:
    """A1–A6 request / command / actual: ``kind`` position | velocity | acceleration."""
    s = r.series
    key, unit, lim = {
        "position": ("q", "°", None),
        "velocity": ("qd", "°/s", "vel_max"),
        "acceleration": ("qdd", "°/s²", "acc_max"),
    }[kind]
    fig, axs = _figure(
        12,
        8.5,
        3,
        2,
        sharex=True,
        margins={
            "left": 0.06,
            "right": 0.93 if kind == "position" else 0.98,
            "top": 0.9,
            "bottom": 0.06,
            "hspace": 0.42,
            "wspace": 0.28 if kind == "position" else 0.16,
        },
    )
    t = s["t"]
    pk = r.figures["peak_pct_quiet"]
    for j in range(6):
        ax = axs[j // 2, j % 2]
        ax.plot(t, np.degrees(s[f"{key}_req"][:, j]), "-", color=C_PLAN, lw=1.6, label="request (planned)")
        ax.plot(t, np.degrees(s[f"{key}_cmd"][:, j]), "--", color=C_CMD, lw=1.0, label="command (sent)")
        ax.plot(t, np.degrees(s[f"{key}_act"][:, j]), "-", color=C_ACT, lw=0.8, label="actual (Kalman)")
        title = AXES[j]
        if lim is None:  # positions: the curves coincide at this scale, show the residual too
            res = np.degrees(s["q_act_aligned"][:, j] - s["q_cmd"][:, j]) * 1e3
            ax2 = ax.twinx()
            ax2.plot(t, res, "-", color="0.5", lw=0.6)
            ax2.set_ylabel("actual − command, delay removed (m°)", fontsize=7, color="0.4")
            ax2.tick_params(labelsize=7, colors="0.4")
            fin = res[np.isfinite(res)]
            if fin.size:
                m = max(float(np.percentile(np.abs(fin), 99.5)) * 1.5, 1e-3)
                ax2.set_ylim(-m, m)
        else:
            L = math.degrees(float(s[lim][j]))
            # scale to the request and the actual: a held command after a lost packet is a spike
            ref = np.degrees(np.concatenate((s[f"{key}_req"][:, j], s[f"{key}_act"][:, j])))
            ref = ref[np.isfinite(ref)]
            ymax = max(float(np.abs(ref).max()) if ref.size else 0.0, 1e-6)
            if L < 3 * ymax:
                for sign in (1, -1):
                    ax.axhline(sign * L, color="k", lw=0.6, ls=":")
                ymax = max(ymax, L)
            ax.set_ylim(-1.15 * ymax, 1.15 * ymax)
            spike = float(np.abs(np.degrees(s[f"{key}_cmd"][:, j])).max())
            title += (
                f" — peak {pk['request'][kind][j]:.0f} % planned, {pk['actual'][kind][j]:.0f} % actual "
                f"of {L:.0f} {unit}"
            )
            if spike > 1.15 * ymax:
                title += f"\ncommand spikes at RSI events up to {spike:.0f} {unit} (clipped)"
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=7, loc="best")
    for ax in axs[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(
        f"{_title(r)} — joint {kind}; the actual lags by {r.figures['delay'] * 1e3:.1f} ms", fontsize=10, y=0.985
    )
    return _save(fig, path)


def plot_latency(latency_us: np.ndarray, cycle_us: float, path: Path, title: str) -> Path:
    """Histogram of the reply latency (log counts) with the cycle and percentiles marked."""
    x = np.asarray(latency_us, float)
    x = x[np.isfinite(x)]
    fig, ax = _figure(8, 4)
    ax = ax[0, 0]
    if x.size:
        top = max(float(x.max()), cycle_us) * 1.05
        bins = np.arange(0.0, top + 50.0, 50.0)
        ax.hist(x, bins=bins, color=C_PLAN, log=True)
        p50, p99 = np.percentile(x, [50, 99])
        for v, lab, c in (
            (p50, f"p50 {p50:.0f} µs", "k"),
            (p99, f"p99 {p99:.0f} µs", C_CMD),
            (cycle_us, f"cycle {cycle_us:.0f} µs (late above)", C_WP),
        ):
            ax.axvline(v, color=c, lw=1, ls="--", label=lab)
        late = int(np.sum(x > cycle_us))
        ax.set_title(f"{title} — reply latency, {x.size} packets, {late} late", fontsize=9)
    ax.set_xlabel("reply latency (µs)")
    ax.set_ylabel("packets")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_delay(r: CourseReport, path: Path) -> Path:
    """Cross-correlation of command and actual against the lag, with the estimated delay."""
    s = r.series
    fig, ax = _figure(6, 3.5)
    ax = ax[0, 0]
    lag = s["delay_lags"] * 1e3
    c = s["delay_correlation"]
    ax.plot(lag, 1 - c, "-", color=C_PLAN)
    ax.axvline(r.figures["delay"] * 1e3, color=C_CMD, ls="--", label=f"delay {r.figures['delay'] * 1e3:.1f} ms")
    ax.set_yscale("log")
    ax.set_xlabel("lag of the actual behind the command (ms)")
    ax.set_ylabel("1 − correlation")
    ax.set_title(f"{_title(r)} — servo delay", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_course(r: CourseReport, out: str | Path) -> dict[str, str]:
    """All figures of a course into ``out``; returns kind → file name (relative to ``out``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names: dict[str, str] = {}

    def put(kind: str, fn, *args) -> None:
        name = f"{r.key}_{kind}.png"
        fn(r, out / name, *args) if args else fn(r, out / name)
        names[kind] = name

    put("top_view", plot_top)
    put("path_error", plot_path_error)
    put("laydown_speed", plot_speed)
    put("laser", plot_laser)
    put("joint_position", plot_joints, "position")
    put("joint_velocity", plot_joints, "velocity")
    put("joint_acceleration", plot_joints, "acceleration")
    name = f"{r.key}_latency.png"
    plot_latency(r.series["latency_us"], float(r.series["cycle_us"]), out / name, _title(r))
    names["latency"] = name
    put("servo_delay", plot_delay)
    return names


def plot_run_latency(reports: list[CourseReport], out: str | Path, name: str = "run_latency.png") -> str:
    """Latency histogram over all courses of a report; returns the file name."""
    lat = np.concatenate([r.series["latency_us"] for r in reports]) if reports else np.zeros(0)
    cycle = float(reports[0].series["cycle_us"]) if reports else 4000.0
    plot_latency(lat, cycle, Path(out) / name, f"{len(reports)} course(s)")
    return name
