"""The compaction roller on the mold: it may touch the mold only where it presses the tow.

The roller is a cylinder of radius ``process.roller_radius`` and width ``process.roller_width``
with its axis along the TCP frame's y (across the course, in the mold's tangent plane) and its
bottom line through the TCP (the TCP frame's z points into the mold, see
:func:`~layla_planner.geometry.tcp_frames`). Along the deposit that bottom line is the contact
patch: it lies on the mold. Anywhere else — its edges where the mold is concave across the
course, its front and back where the mold rises ahead of it, any pose of the lifts — the roller
must stay out of the mold, within the little its rubber gives (``process.roller_compliance``).
The planner measures this for every course on a curved mold (``TrajectoryInfo.roller_sink``)
and warns where it is exceeded; it does not refuse the course: on the shipped Rik molds the
waypoints themselves describe troughs narrower than the roller at 78 of the 111 places it
warns about (the reconstruction follows them, it does not make them; the other 33, at most
1.4 mm deep, are the fit's: docs/design.md, benchmarks/roller_creases.py), laid today. ``layla plan``
counts them in its report and summary.json, ``layla check`` names them per course.

:func:`roller_sink` measures that on the lower half of the roller's surface (points at
:data:`ANGLES` around its axis and :data:`ACROSS` positions across its width) for any number of
TCP poses. A point is inside the mold if it lies below the (offset) height field; the depth is
the vertical gap times the normal's z at the pose (first order in the slope; exact
:meth:`~layla_planner.surface.HeightField.signed_distance` for the deepest point reported).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Angles around the roller's axis of the checked points, rad (0: the bottom line, ± towards the
#: front and back). The lower half: the upper half faces away from the mold.
ANGLES = np.radians([-75.0, -50.0, -25.0, 0.0, 25.0, 50.0, 75.0])
#: Checked positions across the roller's width (both edges included).
ACROSS = 7
#: Arc length between checked poses of a course, m (a reconstructed mold has knots 25–40 mm
#: apart, a mesh's surface a 5 mm grid: nothing it holds fits between two poses).
STEP = 0.004


@dataclass(frozen=True)
class RollerSink:
    """The deepest point of the roller inside the mold over a set of poses.

    Attributes:
        depth: how far it is inside the mold, m (≤ 0: the roller is clear everywhere but on its
            contact patch).
        index: the pose (index into the poses given).
        across: its position across the roller from the TCP, m (along the TCP frame's y).
        angle: its angle around the roller's axis from the bottom line, rad.
    """

    depth: float
    index: int
    across: float
    angle: float

    def where(self) -> str:
        """'at the roller's edge 15 mm left of the course, 40° ahead of its bottom line'."""
        side = "on the course" if abs(self.across) < 1e-6 else f"{abs(self.across) * 1e3:.0f} mm "
        if abs(self.across) >= 1e-6:
            side += "left of the course" if self.across > 0 else "right of the course"
        turn = "on its bottom line" if abs(self.angle) < 1e-9 else f"{np.degrees(abs(self.angle)):.0f}° "
        if abs(self.angle) >= 1e-9:
            turn += "ahead of its bottom line" if self.angle > 0 else "behind its bottom line"
        return f"{side}, {turn}"


def _across(width: float) -> np.ndarray:
    """Positions across the roller of the checked points, m (along the TCP frame's y)."""
    return np.linspace(-0.5 * width, 0.5 * width, ACROSS)


def roller_points(T_tcp: np.ndarray, radius: float, width: float) -> np.ndarray:
    """Points (K, A·U, 3) of the lower half of the roller at TCP poses T_tcp (K, 4, 4) (laminate
    frame, m); point ``a·U + u`` is at angle :data:`ANGLES`\\[a] and across position u."""
    T = np.asarray(T_tcp, float).reshape(-1, 4, 4)
    phi = ANGLES[:, None]
    u = _across(width)[None, :]
    # in the TCP frame (x = −heading, y across to the left, z into the mold)
    local = np.stack(
        np.broadcast_arrays(radius * np.sin(phi), u, -radius * (1.0 - np.cos(phi))),
        axis=-1,
    ).reshape(-1, 3)
    # the rows of every rotation (K·3, 3) times the points' columns (3, N): one matrix product
    # (an einsum over the poses took 40× longer)
    rotated = (T[:, :3, :3].reshape(-1, 3) @ local.T).reshape(len(T), 3, -1)
    return np.ascontiguousarray(rotated.transpose(0, 2, 1)) + T[:, None, :3, 3]


def roller_sink(surface, offset: float, T_tcp: np.ndarray, radius: float, width: float) -> RollerSink:
    """The deepest point of the roller inside the mold ``surface`` (a
    :class:`~layla_planner.surface.HeightField`, laminate frame, the ply ``offset`` m above it)
    over the TCP poses T_tcp (K, 4, 4). The contact patch itself (bottom line, on the course)
    measures ~0 by construction; anything deeper than the roller's compliance is a collision."""
    T = np.asarray(T_tcp, float).reshape(-1, 4, 4)
    P = roller_points(T, radius, width)
    K, N = P.shape[:2]
    flat = P.reshape(-1, 3)
    (f,) = surface.evaluate(flat[:, :2])
    # the normal's z there: the pose's own (the roller stands on the surface along its normal)
    nz = np.repeat(np.maximum(-T[:, 2, 2], 1e-3), N)
    depth = (f + offset / nz - flat[:, 2]) * nz  # > 0: below the offset surface
    i = int(np.argmax(depth))
    d = float(depth[i])
    if d > 0.0:  # the reported figure exact
        d = float(-surface.signed_distance(flat[i : i + 1], offset)[0])
    a, u = divmod(i % N, ACROSS)
    across = float(_across(width)[u])
    # the frame's x is −heading: an angle towards +x is behind the roller's direction of travel
    return RollerSink(depth=d, index=i // N, across=across, angle=-float(ANGLES[a]))
