"""Are the mold creases under the roller the waypoints' or the reconstruction's?

    .venv/bin/python benchmarks/roller_creases.py DIR [DIR ...]

DIR is the output of ``layla plan FILE --repair -o DIR`` (summary.json). For every course whose
roller would be deeper in the mold than its compliance (the planner's warning: where, how deep),
the concavity across the course there is measured twice: on the reconstructed surface (a
quadratic through its heights ±30 mm across the course) and from the waypoints alone (a
quadratic through the waypoints of every course of the layer within ±30 mm across and ±8 mm
along). Prints per place: the planner's depth, the waypoints used, both radii, the sagitta under
the roller's edges (±15 mm) implied by the waypoints' quadratic, and whether the place is inside
the covered area; then how many places the waypoints themselves show as concave. The place is
found on the course's waypoint polyline at the warning's arc length (within a few mm of the
planned path; beyond the ends along the end segments).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from layla_planner.cell import default_cell  # noqa: E402
from layla_planner.defects import screen_course  # noqa: E402
from layla_planner.laminate import index_laminate  # noqa: E402
from layla_planner.pathsearch import PlanningError  # noqa: E402
from layla_planner.surface import laminate_mold  # noqa: E402

HALF_ACROSS = 0.03  # m
HALF_ALONG = 0.008  # m
EDGE = 0.015  # m, half the default roller's width


def _quadratic(a: np.ndarray, z: np.ndarray) -> tuple[float, float]:
    """(curvature 1/m (> 0: concave), second coefficient) of z = c0 + c1 a + c2 a²."""
    c2, c1, _ = np.polyfit(a, z, 2)
    return 2.0 * c2 / (1.0 + c1 * c1) ** 1.5, c2


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dirs", nargs="+")
    args = p.parse_args(argv)
    cell = default_cell()
    real = edge = rows = 0
    print(
        f"{'place':24s} {'sink mm':>7s} {'pts':>4s} {'R wp mm':>8s} {'R surf mm':>9s} {'sag wp mm':>9s} {'covered':>8s}"
    )
    for d in args.dirs:
        doc = json.loads((Path(d) / "summary.json").read_text())
        index = index_laminate(doc["laminate"])
        mold = laminate_mold(index, cell, repair=True)
        layer_pts: dict[int, np.ndarray] = {}
        for c in doc["courses"]:
            notes = [w for w in c.get("warnings") or [] if "roller would be" in w]
            if not notes:
                continue
            depth = float(re.search(r"would be ([\d.]+) mm", notes[0]).group(1))
            s = float(re.search(r"at arc length (-?[\d.]+) mm", notes[0]).group(1)) * 1e-3
            la = c["layer"]
            if la not in layer_pts:
                pts = []
                for e in index.entries:
                    if e.layer == la:
                        try:
                            pts.append(screen_course(index.read(e), cell.process.min_course_length, True)[0].points)
                        except PlanningError:
                            pts.append(index.read(e).points)
                layer_pts[la] = np.concatenate(pts)
            P = screen_course(index.read(la, c["course"]), cell.process.min_course_length, True)[0].points
            seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
            keep = np.concatenate(([True], seg > 1e-9))
            P = P[keep]
            u = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))))
            k = int(np.clip(np.searchsorted(u, s, side="right") - 1, 0, len(P) - 2))
            tan = (P[k + 1] - P[k])[:2] / np.linalg.norm((P[k + 1] - P[k])[:2])
            xy = P[k, :2] + (s - u[k]) * tan
            lat = np.array([-tan[1], tan[0]])
            every = layer_pts[la]
            rel = every[:, :2] - xy
            a, b = rel @ lat, rel @ tan
            near = (np.abs(a) <= HALF_ACROSS) & (np.abs(b) <= HALF_ALONG)
            t = np.linspace(-HALF_ACROSS, HALF_ACROSS, 61)
            k_surf, _ = _quadratic(t, mold.surface_of(la).height(xy + t[:, None] * lat))
            covered = bool(np.all(xy >= every[:, :2].min(axis=0)) and np.all(xy <= every[:, :2].max(axis=0)))
            rows += 1
            if near.sum() >= 4 and np.ptp(a[near]) > HALF_ACROSS:
                k_wp, c2 = _quadratic(a[near], every[near, 2])
                sag = c2 * EDGE * EDGE
                real += int(sag > 0.25e-3 and covered)
            else:
                k_wp, sag = float("nan"), float("nan")
                edge += 1

            def radius(k: float) -> str:
                return (
                    f"{1e3 / k:8.0f}" if np.isfinite(k) and k > 1e-3 else f"{'flat/cvx' if np.isfinite(k) else '—':>8s}"
                )

            print(
                f"{Path(doc['laminate']).stem[:14]:14s} L{la} C{c['course']:<4d} {depth:7.2f} {int(near.sum()):4d} "
                f"{radius(k_wp)} {radius(k_surf):>9s} {sag * 1e3:9.2f} {'yes' if covered else 'NO':>8s}"
            )
    print(
        f"{rows} places: the waypoints alone show the mold concave there (sagitta > 0.25 mm under the roller's "
        f"edges) at {real}; too few waypoints under the roller at {edge}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
