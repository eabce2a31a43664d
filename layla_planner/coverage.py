"""Gaps and overlaps between neighbouring courses of a ply: the design against what is laid.

Smoothing moves each course on its own (within the fit tolerance), so the distance between two
neighbouring tow centerlines — and with it the gap or overlap between the tows — changes. For
each pair of neighbouring courses of a layer (consecutive in the file, as design tools number
them across the ply) the *design* distance is measured from stations every
:data:`STATION_SPACING` along the first course's waypoint polyline to the second's polyline;
the *laid* distance from the same station projected onto the first course's laid (smoothed)
centerline to the second's laid centerline. ``change = laid − design``: positive, the gap
widens (or the overlap shrinks); negative, the courses close up. Distances are measured in the
laminate plane (x, y): the heights are the mold's, and the terraces some design tools leave in
them (which the smoothing irons out) would otherwise count as gaps. Stations whose closest point on
the neighbour is one of its ends (the neighbour stops there) or farther than
:data:`MAX_NEIGHBOUR_DISTANCE` are not neighbours there and are skipped.

Pure functions, SI units (m); frames are the caller's (both inputs in the same one).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "polyline_closest",
    "resample_polyline",
    "PairGaps",
    "LayerGaps",
    "layer_gaps",
    "laminate_gaps",
    "centerline_samples",
    "plot_gaps",
    "STATION_SPACING",
    "LAID_SPACING",
]

#: Arc-length spacing of the measuring stations along a course (m).
STATION_SPACING = 2e-3
#: Farther than this the other course is not a neighbour at that station (m).
MAX_NEIGHBOUR_DISTANCE = 0.05
#: Sampling of a smoothed centerline for the comparison (m).
LAID_SPACING = 1e-3


def centerline_samples(spline, u_end: float, spacing: float = LAID_SPACING) -> np.ndarray:
    """Points (K, 3) of a fitted centerline c(u), u in [0, u_end] (m), every ``spacing``."""
    u = np.linspace(0.0, u_end, max(int(np.ceil(u_end / spacing)), 1) + 1)
    return np.asarray(spline(u), float)


#: Polylines with more vertices than this are searched through a k-d tree of their vertices.
_TREE_MIN_VERTICES = 64
#: Nearest vertices whose adjacent segments are candidates in the k-d tree search.
_TREE_K = 8


def _closest_on_segments(
    p: np.ndarray, a: np.ndarray, ab: np.ndarray, L2: np.ndarray, seg: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closest point of the candidate segments to each point p (n, d): ``a``, ``ab``, ``L2`` the
    candidates' starts, vectors and squared lengths, (n, c, d), (n, c, d), (n, c) (or views
    broadcasting to them), ``seg`` (n, c) their indices."""
    # coordinate by coordinate (d is 2 or 3): NumPy reductions over so short an axis are slow
    dims = range(p.shape[1])
    pa = [p[:, None, i] - a[..., i] for i in dims]
    dot = pa[0] * ab[..., 0]
    for i in dims[1:]:
        dot = dot + pa[i] * ab[..., i]
    t = np.clip(dot / L2, 0.0, 1.0)
    d2 = (pa[0] - t * ab[..., 0]) ** 2
    for i in dims[1:]:
        d2 = d2 + (pa[i] - t * ab[..., i]) ** 2
    k = np.argmin(d2, axis=1)
    r = np.arange(len(p))
    tk = t[r, k]
    f = a[r, k] if a.shape[0] == len(p) else a[0, k]
    fab = ab[r, k] if ab.shape[0] == len(p) else ab[0, k]
    return np.sqrt(d2[r, k]), f + tk[:, None] * fab, seg[r, k], tk


def polyline_closest(p: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points of the polyline ``poly`` (m, d) to points ``p`` (n, d) (any dimension d).

    Returns ``(distance (n,), foot (n, d), interior (n,) bool)``; ``interior`` is False where the
    closest point is an end of the polyline. Short polylines are searched exhaustively (in
    chunks of n × m pairs); long, dense ones (sampled curves, tick paths) through a k-d tree: the
    segments next to the 8 nearest vertices are the candidates.
    """
    p = np.asarray(p, float)
    poly = np.asarray(poly, float)
    if len(poly) == 1:
        d = np.linalg.norm(p - poly[0], axis=1)
        return d, np.broadcast_to(poly[0], p.shape).copy(), np.zeros(len(p), bool)
    a, ab = poly[:-1], np.diff(poly, axis=0)
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-30)
    nseg = len(a)
    if len(poly) > _TREE_MIN_VERTICES:
        from scipy.spatial import cKDTree

        _, v = cKDTree(poly).query(p, k=_TREE_K)
        # on a dense curve the nearest vertices are mostly consecutive, lo … lo + 7: their
        # segments are then the 9 from lo − 1 to lo + 7, not 16 with 7 twice
        lo = v.min(axis=1)
        run = v.max(axis=1) - lo == _TREE_K - 1
        dist = np.empty(len(p))
        foot = np.empty_like(p)
        j = np.empty(len(p), np.intp)
        tj = np.empty(len(p))
        for rows, seg in (
            (run, lo[run, None] + np.arange(-1, _TREE_K)),
            (~run, np.concatenate((v[~run] - 1, v[~run]), axis=1)),
        ):
            if rows.any():
                seg = np.clip(seg, 0, nseg - 1)
                dist[rows], foot[rows], j[rows], tj[rows] = _closest_on_segments(p[rows], a[seg], ab[seg], L2[seg], seg)
    else:
        dist = np.empty(len(p))
        foot = np.empty_like(p)
        j = np.empty(len(p), np.intp)
        tj = np.empty(len(p))
        step = max(1, 250_000 // max(nseg, 1))
        allseg = np.arange(nseg)
        for i in range(0, len(p), step):
            q = p[i : i + step]
            dist[i : i + step], foot[i : i + step], j[i : i + step], tj[i : i + step] = _closest_on_segments(
                q, a[None], ab[None], L2[None], np.broadcast_to(allseg, (len(q), nseg))
            )
    interior = ~(((j == 0) & (tj <= 0.0)) | ((j == nseg - 1) & (tj >= 1.0)))
    return dist, foot, interior


def resample_polyline(poly: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` (m) of arc length along a polyline (ends included)."""
    poly = np.asarray(poly, float)
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))))
    if s[-1] <= 0.0:
        return poly[:1].copy()
    keep = np.concatenate(([True], np.diff(s) > 0.0))
    s, poly = s[keep], poly[keep]
    n = max(int(np.ceil(s[-1] / spacing)), 1) + 1
    st = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(st, s, poly[:, k]) for k in range(poly.shape[1])], axis=1)


@dataclass
class PairGaps:
    """Two neighbouring courses: design distance and its change at every station (m)."""

    layer: int
    course_a: int
    course_b: int
    stations: np.ndarray
    """(k, 3) station positions on course a's design polyline (z = 0: in the plane)."""
    design: np.ndarray
    """(k,) design centerline distance."""
    change: np.ndarray
    """(k,) laid − design distance."""


@dataclass
class LayerGaps:
    """Gap/overlap change over one layer (m)."""

    layer: int
    pairs: list[PairGaps] = field(default_factory=list)

    @property
    def n_stations(self) -> int:
        return int(sum(len(p.change) for p in self.pairs))

    def _all(self, attr: str) -> np.ndarray:
        parts = [getattr(p, attr) for p in self.pairs]
        return np.concatenate(parts) if parts else np.zeros(0)

    def summary(self) -> dict:
        """Figures for reports and JSON: spacing (median/min/max design distance), change
        (max |·| with its sign and place, rms), stations and pairs counted."""
        if not self.n_stations:
            return {"layer": self.layer, "pairs": len(self.pairs), "stations": 0}
        design, change = self._all("design"), self._all("change")
        k = int(np.argmax(np.abs(change)))
        off = 0
        for p in self.pairs:
            if k < off + len(p.change):
                worst, j = p, k - off
                break
            off += len(p.change)
        return {
            "layer": self.layer,
            "pairs": len(self.pairs),
            "stations": int(len(change)),
            "spacing_median": float(np.median(design)),
            "spacing_min": float(design.min()),
            "spacing_max": float(design.max()),
            "change_max": float(change[k]),
            "change_rms": float(np.sqrt(np.mean(change**2))),
            "where": {"courses": [worst.course_a, worst.course_b], "xyz": [float(v) for v in worst.stations[j]]},
        }


def _plane(p: np.ndarray) -> np.ndarray:
    """The x, y columns (n, 2) of points (n, 3): distances in the laminate plane."""
    return np.ascontiguousarray(np.asarray(p, float)[:, :2])


def _pair(layer: int, a: int, b: int, design_a, laid_a, design_b, laid_b) -> PairGaps | None:
    design_a, laid_a, design_b, laid_b = map(_plane, (design_a, laid_a, design_b, laid_b))
    st = resample_polyline(design_a, STATION_SPACING)
    d_design, _, inner = polyline_closest(st, design_b)
    ok = inner & (d_design <= MAX_NEIGHBOUR_DISTANCE)
    if not ok.any():
        return None
    st = st[ok]
    _, on_laid_a, _ = polyline_closest(st, laid_a)
    d_laid, _, inner_laid = polyline_closest(on_laid_a, laid_b)
    keep = inner_laid
    stations = np.column_stack((st[keep], np.zeros(int(keep.sum()))))  # z = 0: in the plane
    return PairGaps(layer, a, b, stations, d_design[ok][keep], (d_laid - d_design[ok])[keep])


def layer_gaps(layer: int, courses: list[tuple[int, np.ndarray, np.ndarray]]) -> LayerGaps:
    """Gap/overlap change between consecutive courses of one layer.

    Args:
        layer: layer number (for the result).
        courses: ``(course number, design waypoints (N, 3), laid centerline (M, 3))`` in file
            order; only consecutive entries are compared (leave a course out and its two
            neighbours are not paired across the hole — pass ``None`` for its arrays).
    """
    out = LayerGaps(layer)
    for (a, da, la), (b, db, lb) in zip(courses, courses[1:]):
        if da is None or db is None or la is None or lb is None or len(da) < 2 or len(db) < 2:
            continue
        pg = _pair(layer, a, b, da, la, db, lb)
        if pg is not None and len(pg.change):
            out.pairs.append(pg)
    return out


def laminate_gaps(
    order: dict[int, list[int]], centerlines: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]
) -> list[LayerGaps]:
    """:func:`layer_gaps` of every layer: ``order`` maps a layer to its course numbers in file
    order, ``centerlines`` (layer, course) to (design waypoints, laid centerline) of the courses
    laid (a course missing there breaks the neighbourhood across it)."""
    out = []
    for layer, courses in order.items():
        rows = [(c, *centerlines.get((layer, c), (None, None))) for c in courses]
        if sum(r[1] is not None for r in rows) >= 2:
            out.append(layer_gaps(layer, rows))
    return out


def plot_gaps(layers: list[LayerGaps], designs: dict[int, list[np.ndarray]], path, title: str = "") -> None:
    """PNG map of each ply: design centerlines, stations coloured by the gap change (mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(len(layers), 1)
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(7 * cols, 5 * rows), squeeze=False)
    vals = np.concatenate([lg._all("change") for lg in layers] + [np.zeros(1)])
    lim = max(float(np.abs(vals).max()) * 1e3, 0.05)
    for ax, lg in zip(axes.ravel(), layers):
        for poly in designs.get(lg.layer, []):
            ax.plot(poly[:, 0], poly[:, 1], color="0.75", lw=0.6)
        sc = None
        for p in lg.pairs:
            sc = ax.scatter(
                p.stations[:, 0], p.stations[:, 1], c=p.change * 1e3, s=3, cmap="coolwarm", vmin=-lim, vmax=lim
            )
        s = lg.summary()
        text = (
            f"layer {lg.layer}: change max {s['change_max'] * 1e3:+.3f} mm, rms {s['change_rms'] * 1e3:.3f} mm"
            if s.get("stations")
            else f"layer {lg.layer}: no neighbouring courses"
        )
        ax.set_title(text, fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        if sc is not None:
            fig.colorbar(sc, ax=ax, label="gap change (mm): + wider, − closer")
    for ax in axes.ravel()[len(layers) :]:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
