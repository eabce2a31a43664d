"""Export defects that a layer shows and no course alone does.

The tows of one layer lie side by side: two tow centerlines of the same layer never come within
:data:`OVERLAP_TOL` (2 mm) of each other in a design (neighbours are a tow width apart, 3–6 mm,
less only where steered courses converge toward a tow drop). From the courses of a layer
together, measured in space (courses stacked up a steep or vertical wall coincide in plan view;
height terraces of 1–4 mm only push two courses apart, and copies carry the same terraces):

*mis-paired straight courses*
    A straight, evenly spaced course stored with each column sorted on its own reads as its
    mirror image and is exactly as smooth, so :mod:`.defects` cannot find it from the course
    alone. Its layer can: the mirror images of parallel ``−θ`` courses cross one another and lie
    on one another (each is mirrored about its own centre), the re-paired courses do not. When
    the layer's courses with sorted columns, as given, cross or lie on others, and re-pairing all
    of them leaves no two courses of the layer on each other, each of them is found
    ``columns_sorted`` (:attr:`~.defects.LayerEvidence.mirrored`). Courses the course-alone test
    already finds count as re-paired both ways.
*duplicate courses*
    A course that lies on another of its layer over at least :data:`DUPLICATE_FRACTION` of its
    length (of two copies of each other, the later in the file): its tow would be laid on the
    other's. Blocking, no repair (which of the two is meant is the designer's call).
*overlapping courses*
    Any other place where two courses of a layer come that close: a crossing, or a stretch of one
    on the other. Reported (``layla check``, the plan's warnings); the courses are laid.
*courses above one another*
    A course that in plan view lies on another of its layer (over :data:`DUPLICATE_FRACTION` of
    its length) but apart from it in space: the layer's mold is not a surface z = f(x, y) seen
    from above (a vertical wall, an undercut), which three columns cannot describe — the mold
    reconstructed from them (a height field) would lay such courses with the roller pointing
    down. Blocking for a three-column course (six columns carry their own normals).

Pure: :func:`layer_evidence` takes the courses (as read) and returns, per course that has
something to tell, a :class:`~.defects.LayerEvidence` for :func:`~.defects.find_defects` /
:func:`~.defects.screen_course`. Units: metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .coverage import polyline_closest, resample_polyline
from .defects import (
    MAX_COORDINATE,
    CourseOverlap,
    LayerEvidence,
    columns_sorted,
    course_length,
    pairing_evident,
)
from .laminate import Course

__all__ = ["layer_evidence", "OVERLAP_TOL", "DUPLICATE_FRACTION", "STATION_SPACING"]

#: Two tow centerlines of one layer closer than this (m) lie on each other.
OVERLAP_TOL = 2e-3
#: A course lying on another over at least this fraction of its length is a copy of it.
DUPLICATE_FRACTION = 0.9
#: Spacing of the measuring stations along a course (m): a crossing at any angle has a station
#: within half of it of the crossing point, so within 1 mm < :data:`OVERLAP_TOL` of the other line.
STATION_SPACING = 2e-3

Key = tuple[int, int]


def _mirrored(p: np.ndarray) -> np.ndarray:
    q = p.copy()
    q[:, 0] = p[::-1, 0]
    return q


def _overlaps(lines: list[np.ndarray], numbers: list[int]) -> dict[int, list[CourseOverlap]]:
    """Every place where two of ``lines`` ((N, 3) polylines, m) come within :data:`OVERLAP_TOL`,
    and every line that in plan view lies on another (over :data:`DUPLICATE_FRACTION` of it) but
    apart from it in space (``stacked``), per line (by position in ``lines``)."""
    from scipy.spatial import cKDTree

    stations = [resample_polyline(p, STATION_SPACING) for p in lines]
    owner = np.concatenate([np.full(len(s), k) for k, s in enumerate(stations)])
    pts = np.concatenate(stations)
    # a station within OVERLAP_TOL of another line (in space or in plan view) has one of that
    # line's stations within OVERLAP_TOL + half a spacing in plan view: the candidates; exact
    # distances to the polyline below
    pairs = cKDTree(pts[:, :2]).query_pairs(OVERLAP_TOL + 0.5 * STATION_SPACING, output_type="ndarray")
    pairs = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
    out: dict[int, list[CourseOverlap]] = {}
    if not len(pairs):
        return out
    both = np.concatenate((pairs, pairs[:, ::-1]))  # station of a, station of b
    a_of, b_of = owner[both[:, 0]], owner[both[:, 1]]
    order = np.lexsort((both[:, 0], b_of, a_of))
    both, a_of, b_of = both[order], a_of[order], b_of[order]
    cuts = np.flatnonzero((np.diff(a_of) != 0) | (np.diff(b_of) != 0)) + 1
    start = np.concatenate(([0], np.cumsum([len(s) for s in stations])))
    lengths = [course_length(p) for p in lines]
    found: dict[tuple[int, int], CourseOverlap] = {}
    for grp in np.split(np.arange(len(both)), cuts):
        a, b = int(a_of[grp[0]]), int(b_of[grp[0]])
        rows = np.unique(both[grp, 0]) - start[a]
        # a course's own ends touching another are a butt joint or a tow drop, not an overlap
        rows = rows[(rows > 0) & (rows < len(stations[a]) - 1)]
        if not len(rows):
            continue
        st = stations[a][rows]
        d, _, inner = polyline_closest(st, lines[b])
        close = inner & (d < OVERLAP_TOL)
        d2, _, inner2 = polyline_closest(st[:, :2], lines[b][:, :2])
        plan = inner2 & (d2 < OVERLAP_TOL)
        stacked = (
            float(plan.sum()) * STATION_SPACING >= DUPLICATE_FRACTION * lengths[a] and close.sum() < 0.5 * plan.sum()
        )
        if not (close.any() or stacked):
            continue
        if stacked:
            close = plan
            k = int(np.argmin(np.where(plan, d, np.inf)))
            gap = float(np.median(d[plan]))
        else:
            k = int(np.argmin(np.where(close, d, np.inf)))
            gap = float(d[k])
        xyz = st[k]
        length = float(close.sum()) * STATION_SPACING
        nearest = int(np.argmin(np.sum((lines[a] - xyz) ** 2, axis=1)))
        found[a, b] = CourseOverlap(
            other=numbers[b],
            length=length,
            fraction=min(1.0, length / max(lengths[a], 1e-12)),
            closest=gap,
            index=nearest,
            xy=(float(xyz[0]), float(xyz[1])),
            stacked=stacked,
        )
    for (a, b), ov in sorted(found.items()):
        back = found.get((b, a))
        copy = (
            not ov.stacked
            and ov.fraction >= DUPLICATE_FRACTION
            and (back is None or back.fraction < DUPLICATE_FRACTION or a > b)  # of two copies: the later
        )
        out.setdefault(a, []).append(
            CourseOverlap(
                ov.other, ov.length, ov.fraction, ov.closest, ov.index, ov.xy, duplicate=copy, stacked=ov.stacked
            )
        )
    return out


def _touching(ov: dict[int, list[CourseOverlap]]) -> dict[int, list[CourseOverlap]]:
    """The overlaps in space only (not courses above one another)."""
    kept = {k: [o for o in v if not o.stacked] for k, v in ov.items()}
    return {k: v for k, v in kept.items() if v}


def _pairs(ov: dict[int, list[CourseOverlap]], numbers: list[int]) -> int:
    """Unordered pairs of courses in ``ov``."""
    return len({tuple(sorted((numbers[k], o.other))) for k, v in ov.items() for o in v})


def layer_evidence(courses: Sequence[Course]) -> dict[Key, LayerEvidence]:
    """What the courses of each layer show about each of them (only courses with something to
    tell are keys: ``(layer, course)``). ``courses``: every course of the file (or of the layers
    to check), as read; courses whose coordinates are not metres take no part."""
    by_layer: dict[int, list[Course]] = {}
    for c in courses:
        if len(c.points) >= 2 and float(np.abs(c.points).max()) <= MAX_COORDINATE:
            by_layer.setdefault(c.layer, []).append(c)
    out: dict[Key, LayerEvidence] = {}
    for layer, cs in by_layer.items():
        if len(cs) < 2:
            continue
        given = [np.ascontiguousarray(c.points, float) for c in cs]
        numbers = [c.course for c in cs]
        sorted_ = [k for k, c in enumerate(cs) if len(c.points) >= 3 and columns_sorted(c.points)]
        evident = {k for k in sorted_ if pairing_evident(cs[k].points)}
        lines = [_mirrored(p) if k in evident else p for k, p in enumerate(given)]
        ov = _overlaps(lines, numbers)
        ambiguous = [k for k in sorted_ if k not in evident]
        mirrored: set[int] = set()
        touching = _touching(ov)
        if ambiguous and any(k in touching for k in ambiguous):
            alt = [_mirrored(p) if k in ambiguous else p for k, p in enumerate(lines)]
            ov_alt = _overlaps(alt, numbers)
            if not _touching(ov_alt):
                n_on = len(touching)
                why = (
                    f"as given, {n_on} of the layer's {len(cs)} courses cross or lie on one another "
                    f"({_pairs(touching, numbers)} pairs closer than {OVERLAP_TOL * 1e3:g} mm); with the "
                    f"{len(ambiguous) + len(evident)} whose columns are each sorted re-paired, none do"
                )
                mirrored = set(ambiguous)
                for k in mirrored:
                    out[layer, numbers[k]] = LayerEvidence(mirrored=why)
                ov = ov_alt
        for k, found in ov.items():
            prev = out.get((layer, numbers[k]), LayerEvidence())
            out[layer, numbers[k]] = LayerEvidence(mirrored=prev.mirrored, overlaps=tuple(found))
    return out
