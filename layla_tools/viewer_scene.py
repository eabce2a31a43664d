"""The scene of ``layla view``: cell, robot, courses and TCP trail as nodes of a viser server.

Everything here draws; nothing plans, subscribes or keeps time (that is :mod:`layla_tools.viewer`).
Units are metres; the world frame of the scene is the robot base frame (z up).

Scene tree (node names; tests and people look for these)::

    /floor                      grid on the floor (z = 0)
    /lights/sky                 hemisphere light (with viser's default directional lights)
    /robot                      the arm, one frame per URDF link (world poses, updated per frame)
    /robot/<link>/visual<k>     the link's URDF visuals, as pinocchio reads them (cylinders, boxes, spheres, meshes)
    /robot/tool0/tool           the tool body (tool0 → TCP)
    /robot/tool0/tcp            the TCP frame (axes); /robot/tool0/tcp/laser: red when the laser is on
    /table                      the table under the mold (world frame)
    /laminate                   the laminate (mold) frame, axes shown
    /laminate/mold              the mold plate
    /laminate/courses/<lam>/L<l>           a layer's courses (shown or hidden together)
    /laminate/courses/<lam>/L<l>/C<c>      a course's waypoints, coloured by state
    /laminate/paths/<lam>/L<l>/C<c>/approach | retract   the planned approach / retract
    /trail/<k>                  the TCP trail (chunks), coloured by laydown speed, grey with the laser off
    /collision                  the collision model (hidden unless asked for: the "collision bodies" box)
    /collision/moving/<body>    the arm's capsules and the head's (posed per frame, world frame)
    /collision/fixed/<body>     table, mold box or surface, cell obstacles (world frame)
    /closest                    closest pair of the course / transfer (hidden unless asked for)
    /closest/segment, /closest/label   the segment between its two closest points, and its distance

``viser`` is imported lazily by the caller (:func:`layla_tools.viewer.require_viser`); this
module needs only numpy at import time and receives the server's ``scene`` API.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

if TYPE_CHECKING:
    import viser

# --- colours (RGB 0..255) ------------------------------------------------------------------------
ROBOT_COLOR = (255, 102, 0)
"""KUKA orange."""
BASE_COLOR = (70, 70, 75)
TOOL_COLOR = (90, 90, 100)
MOLD_COLOR = (178, 160, 125)
TABLE_COLOR = (150, 150, 155)
LASER_ON_COLOR = (255, 0, 0)
LASER_OFF_COLOR = (60, 60, 60)
APPROACH_COLOR = (60, 150, 255)
RETRACT_COLOR = (255, 140, 200)
TRAIL_OFF_COLOR = (150, 150, 150)
"""Trail colour where the laser is off (approach, retract)."""
MOVING_BODY_COLOR = (40, 160, 255)
"""Collision capsules of the arm and head (drawn see-through)."""
FIXED_BODY_COLOR = (255, 80, 60)
"""Fixed collision bodies: table, mold, obstacles."""
CLOSEST_COLOR = (255, 0, 200)
BODY_OPACITY = 0.35
CLOSEST_THICKNESS = 0.004

#: Course state → colour. Live states are the daemon's queue states plus "laying" (the course
#: being executed now) and "not queued" (a course of a shown layer without a job); planned
#: playback uses "planned" (not laid yet), "laying", "done" and "failed".
STATE_COLORS: dict[str, tuple[int, int, int]] = {
    "not queued": (205, 205, 210),
    "planned": (120, 130, 150),
    "queued": (120, 130, 150),
    "planning": (110, 150, 220),
    "ready": (60, 110, 230),
    "laying": (255, 200, 0),
    "executing": (255, 200, 0),
    "done": (30, 170, 60),
    "deviated": (240, 130, 20),  # laid, outside a tolerance
    "failed": (220, 25, 25),
    "interrupted": (190, 0, 190),
    "cancelled": (95, 95, 95),
}
STATE_LEGEND = ("not queued", "queued", "ready", "laying", "done", "deviated", "failed", "interrupted", "cancelled")

#: Speed colour map anchors (viridis): slow = purple … nominal ≈ green … fast = yellow.
SPEED_CMAP = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)

COURSE_THICKNESS = 0.008
"""World-space width of a course line, m."""
PATH_THICKNESS = 0.002
TRAIL_THICKNESS = 0.003
TRAIL_LIFT = 0.003
"""The trail is drawn this far above the TCP (m), over the course line it lays, narrower than it."""
TRAIL_CHUNK = 400
"""Segments per trail node: full chunks are sent once, only the open one is re-sent."""
LIFT = 0.0008
"""Courses are drawn this far above the waypoints (m) so the mold plate does not hide them."""


def speed_colors(v: np.ndarray, v_max: float) -> np.ndarray:
    """RGB uint8 (N, 3) of speeds ``v`` (m/s) on the viridis scale 0 … ``v_max``."""
    x = np.clip(np.asarray(v, float) / max(float(v_max), 1e-9), 0.0, 1.0) * (len(SPEED_CMAP) - 1)
    i = np.minimum(x.astype(int), len(SPEED_CMAP) - 2)
    f = (x - i)[:, None]
    return np.round(SPEED_CMAP[i] * (1 - f) + SPEED_CMAP[i + 1] * f).astype(np.uint8)


def pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, xyz) of a 4×4 transform."""
    return rotation_wxyz(T[:3, :3]), np.asarray(T[:3, 3], float).copy()


def rotation_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, as viser wants it."""
    return Rotation.from_matrix(np.asarray(R, float)).as_quat(scalar_first=True)


#: The vertical field of view the viewer's camera is framed for (viser's default), rad.
CAMERA_FOV = math.radians(75.0)


def view_direction(target: np.ndarray) -> np.ndarray:
    """Unit vector from a ``target`` (robot base frame, m) to the camera looking at it: from
    outside the cell (away from the robot base), beside and above, the arm behind the target."""
    away = np.array([target[0], target[1], 0.0], float)
    n = float(np.linalg.norm(away))
    away = away / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    side = np.array([-away[1], away[0], 0.0])
    v = 0.75 * away - 0.45 * side + np.array([0.0, 0.0, 1.0])
    return v / np.linalg.norm(v)


def frame_points(
    points: np.ndarray, fov: float = CAMERA_FOV, margin: float = 1.25, min_radius: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) of a camera that shows all ``points`` ((N, 3), robot base frame, m)
    as large as the view allows: it looks at the centre of their bounding box along
    :func:`view_direction`, from where the box's bounding sphere (radius at least
    ``min_radius``) fills the vertical field of view ``fov`` (rad) but for ``margin``."""
    p = np.asarray(points, float).reshape(-1, 3)
    lo, hi = p.min(axis=0), p.max(axis=0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, min_radius)
    dist = margin * radius / math.sin(fov / 2)
    return centre + dist * view_direction(centre), centre


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """(N, 3) polyline → (N-1, 2, 3) segments (empty (0, 2, 3) for fewer than two points)."""
    p = np.asarray(points, np.float32).reshape(-1, 3)
    if len(p) < 2:
        return np.zeros((0, 2, 3), np.float32)
    return np.stack((p[:-1], p[1:]), axis=1)


def node_chunk(text: str) -> str:
    """A scene-node name part from any text (file stems may hold spaces or dots)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_") or "laminate"


# --- the arm ---------------------------------------------------------------------------------------
#: pinocchio's colour of a URDF visual that names no material (the viewer's own colours apply).
_PIN_DEFAULT_RGBA = (0.9, 0.9, 0.9, 1.0)


def visual_model(robot):
    """pinocchio's visual ``GeometryModel`` of ``robot`` (a :class:`~layla_planner.robot.RobotModel`):
    the URDF's ``<visual>`` shapes (the geometry its kinematic model ignores), each attached to a
    joint with its placement; mesh files are resolved next to the URDF."""
    import pinocchio as pin

    urdf = str(robot.urdf_path)
    return pin.buildGeomFromUrdf(robot.pin_model, urdf, pin.GeometryType.VISUAL, package_dirs=[str(Path(urdf).parent)])


class RobotView:
    """The arm from its URDF, through pinocchio: one scene frame per link (pinocchio's body
    frames), the link's visuals (:func:`visual_model`) under it, posed by pinocchio's forward
    kinematics of the same model the planner uses. The tool is a cylinder from ``tool0`` to the
    TCP; the TCP frame carries the laser spot.
    """

    def __init__(self, scene, robot, tcp: np.ndarray, name: str = "/robot") -> None:
        import pinocchio as pin

        self.robot = robot
        self.name = name
        model = robot.pin_model
        self._data = model.createData()
        #: pinocchio frame id → link name, for every link (body frame) of the URDF
        self._links = {i: f.name for i, f in enumerate(model.frames) if f.type == pin.FrameType.BODY}
        self.root = scene.add_frame(name, show_axes=False)
        self.frames = {link: scene.add_frame(f"{name}/{link}", show_axes=False) for link in self._links.values()}
        if "tool0" not in self.frames:
            raise ValueError(f"{robot.urdf_path}: no tool0 link")
        base = next(iter(self._links.values()))  # the root link: the robot's base frame
        count: dict[str, int] = {}
        for g in visual_model(robot).geometryObjects:
            link = model.frames[g.parentFrame].name
            k = count[link] = count.get(link, -1) + 1
            # the visual's placement is in its joint's frame; the node sits in its link's frame
            local = model.frames[g.parentFrame].placement.inverse() * g.placement
            self._add_visual(scene, f"{name}/{link}/visual{k}", g, np.asarray(local.homogeneous), link == base)
        tcp = np.asarray(tcp, float)
        d = tcp[:3, 3]
        length = float(np.linalg.norm(d))
        if length > 1e-3:
            z = d / length
            x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
            x /= np.linalg.norm(x)
            R = np.column_stack((x, np.cross(z, x), z))
            scene.add_cylinder(
                f"{name}/tool0/tool",
                radius=0.045,
                height=length,
                color=TOOL_COLOR,
                wxyz=rotation_wxyz(R),
                position=d / 2,
            )
        wxyz, xyz = pose(tcp)
        self.tcp_frame = scene.add_frame(
            f"{name}/tool0/tcp", axes_length=0.12, axes_radius=0.006, wxyz=wxyz, position=xyz
        )
        self.laser = scene.add_icosphere(
            f"{name}/tool0/tcp/laser", radius=0.012, color=LASER_OFF_COLOR, subdivisions=2, cast_shadow=False
        )
        self._laser_on: bool | None = None
        self.q: np.ndarray | None = None

    def _add_visual(self, scene, node: str, g, local: np.ndarray, is_base: bool) -> None:
        """One pinocchio ``GeometryObject`` (coal shape or mesh file) as a scene node."""
        rgba = tuple(float(x) for x in g.meshColor)
        color = (
            tuple(int(round(255 * x)) for x in rgba[:3])
            if not np.allclose(rgba, _PIN_DEFAULT_RGBA)
            else (BASE_COLOR if is_base else ROBOT_COLOR)
        )
        wxyz, xyz = pose(local)
        shape = type(g.geometry).__name__
        geo = g.geometry
        if shape == "Cylinder":
            scene.add_cylinder(node, radius=geo.radius, height=2 * geo.halfLength, color=color, wxyz=wxyz, position=xyz)
        elif shape == "Box":
            scene.add_box(node, color=color, dimensions=tuple(2 * np.asarray(geo.halfSide)), wxyz=wxyz, position=xyz)
        elif shape == "Sphere":
            scene.add_icosphere(node, radius=geo.radius, color=color, wxyz=wxyz, position=xyz)
        elif g.meshPath and Path(g.meshPath).is_file():  # a mesh (unresolved package:// URIs: nothing to draw)
            import trimesh  # a dependency of viser

            mesh = trimesh.load_mesh(g.meshPath)
            scene.add_mesh_simple(
                node,
                np.asarray(mesh.vertices) * np.asarray(g.meshScale),
                np.asarray(mesh.faces),
                color=color,
                wxyz=wxyz,
                position=xyz,
            )

    def link_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """World (robot base) pose of every link for joints ``q`` (6,), rad."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.robot.pin_model, self._data, np.asarray(q, float))
        return {link: np.asarray(self._data.oMf[i].homogeneous) for i, link in self._links.items()}

    def update(self, q: np.ndarray) -> None:
        q = np.asarray(q, float)
        if self.q is not None and np.array_equal(q, self.q):
            return
        self.q = q.copy()
        for link, T in self.link_poses(q).items():
            h = self.frames[link]
            h.wxyz, h.position = pose(T)

    def set_laser(self, on: bool) -> None:
        if on != self._laser_on:
            self._laser_on = on
            self.laser.color = LASER_ON_COLOR if on else LASER_OFF_COLOR


# --- cell --------------------------------------------------------------------------------------------
class CellView:
    """Floor, laminate frame, mold plate and table."""

    def __init__(self, scene, laminate_matrix: np.ndarray) -> None:
        self.scene = scene
        self.base_T_lam = np.asarray(laminate_matrix, float)
        # plain lights, no image-based lighting: the page renders at once even without a GPU
        # (cell PCs, remote desktops); viser's default directional lights cast the shadows
        scene.configure_environment_map(None)
        scene.add_light_hemisphere(
            "/lights/sky", sky_color=(255, 255, 255), ground_color=(110, 110, 120), intensity=2.0
        )
        scene.add_grid("/floor", width=8.0, height=8.0, cell_size=0.25, section_size=1.0, plane="xy")
        wxyz, xyz = pose(self.base_T_lam)
        self.laminate = scene.add_frame("/laminate", axes_length=0.2, axes_radius=0.006, wxyz=wxyz, position=xyz)
        self._bounds: tuple | None = None
        self.set_extent(None)

    @property
    def bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(lo, hi) corners of the mold plate's top, laminate frame, m."""
        assert self._bounds is not None
        return self._bounds

    def set_extent(self, points: np.ndarray | None, margin: float = 0.1, min_size: float = 0.8) -> None:
        """Size the mold plate to the courses' waypoints (laminate frame, (N, 3)), table under it."""
        if points is None or len(points) == 0:
            lo, hi = np.zeros(3), np.zeros(3)
        else:
            lo, hi = points.min(axis=0), points.max(axis=0)
        mid = (lo + hi) / 2
        half = np.maximum((hi - lo) / 2 + margin, min_size / 2)
        lo = np.round(np.array([mid[0] - half[0], mid[1] - half[1], lo[2]]), 3)
        hi = np.round(np.array([mid[0] + half[0], mid[1] + half[1], hi[2]]), 3)
        bounds = (tuple(lo), tuple(hi))
        if bounds == self._bounds:
            return
        self._bounds = bounds
        thick = 0.03
        dims = (float(hi[0] - lo[0]), float(hi[1] - lo[1]), thick)
        centre = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] - thick / 2 - 0.0005)
        self.scene.add_box("/laminate/mold", color=MOLD_COLOR, dimensions=dims, position=centre)
        # the table: under the plate's footprint, from the floor to the plate's underside
        corners = np.array([[x, y, lo[2] - thick - 0.0005, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        world = (self.base_T_lam @ corners.T).T[:, :3]
        top = float(world[:, 2].min())
        if top > 0.05:
            a, b = world[:, :2].min(axis=0), world[:, :2].max(axis=0)
            self.scene.add_box(
                "/table",
                color=TABLE_COLOR,
                dimensions=(float(b[0] - a[0]), float(b[1] - a[1]), top),
                position=(float(a[0] + b[0]) / 2, float(a[1] + b[1]) / 2, top / 2),
            )


class CourseView:
    """Course lines on the mold (laminate frame), coloured by state, and planned approach/retract."""

    def __init__(self, scene) -> None:
        self.scene = scene
        self.lines: dict[tuple, viser.LineSegmentsHandle] = {}
        self.states: dict[tuple, str] = {}
        self.points: dict[tuple, np.ndarray] = {}
        self.paths: set[tuple] = set()
        self.tags: dict[str, str] = {}
        self.groups: dict[tuple, tuple] = {}
        self.shown: set[int] | None = None

    def tag(self, source: str) -> str:
        """The node-name part of a laminate source (its file stem, made unique)."""
        t = self.tags.get(source)
        if t is None:
            base = node_chunk(Path(source).stem)
            t, n = base, 2
            while t in self.tags.values():
                t, n = f"{base}_{n}", n + 1
            self.tags[source] = t
        return t

    def node(self, key: tuple) -> str:
        """Scene node of a course line."""
        source, layer, course = key
        return f"{self._group(source, layer)[0]}/C{course}"

    def path_node(self, key: tuple) -> str:
        """Scene node holding a course's ``approach`` and ``retract``."""
        source, layer, course = key
        return f"{self._group(source, layer)[1]}/C{course}"

    def _group(self, source: str, layer: int) -> tuple[str, str]:
        g = (source, layer)
        if g not in self.groups:
            tag = self.tag(source)
            names = (f"/laminate/courses/{tag}/L{layer}", f"/laminate/paths/{tag}/L{layer}")
            visible = self.shown is None or layer in self.shown
            self.groups[g] = (names, [self.scene.add_frame(n, show_axes=False, visible=visible) for n in names])
        return self.groups[g][0]

    def layers(self) -> list[int]:
        return sorted({layer for _, layer in self.groups})

    def show_layers(self, layers: set[int] | None) -> None:
        """Show only these layers' courses and paths (None: all)."""
        if layers == self.shown:
            return
        self.shown = None if layers is None else set(layers)
        for (_, layer), (_, handles) in self.groups.items():
            for h in handles:
                h.visible = layers is None or layer in layers

    def add(self, key: tuple, points: np.ndarray, state: str) -> None:
        """``key`` = (source, layer, course); ``points`` (N, 3) in the laminate frame."""
        pts = np.asarray(points, float) + [0.0, 0.0, LIFT]
        seg = polyline_segments(pts)
        if len(seg) == 0:
            return
        self.points[key] = np.asarray(points, float)
        self.states[key] = state
        self.lines[key] = self.scene.add_line_segments(
            self.node(key), seg, self._colors(len(seg), state), thickness=COURSE_THICKNESS
        )

    @staticmethod
    def _colors(n: int, state: str) -> np.ndarray:
        return np.broadcast_to(np.array(STATE_COLORS.get(state, (128, 128, 128)), np.uint8), (n, 2, 3)).copy()

    def set_state(self, key: tuple, state: str) -> None:
        h = self.lines.get(key)
        if h is None or self.states.get(key) == state:
            return
        self.states[key] = state
        h.colors = self._colors(len(h.points), state)

    def add_paths(self, key: tuple, approach: np.ndarray | None, retract: np.ndarray | None) -> None:
        """Planned approach and retract TCP paths, (N, 3) each in the laminate frame."""
        base = self.path_node(key)
        for part, pts, color in (("approach", approach, APPROACH_COLOR), ("retract", retract, RETRACT_COLOR)):
            if pts is None:
                continue
            seg = polyline_segments(pts)
            if len(seg):
                self.scene.add_line_segments(f"{base}/{part}", seg, color, thickness=PATH_THICKNESS)
        self.paths.add(key)

    def all_points(self) -> np.ndarray | None:
        return np.concatenate(list(self.points.values())) if self.points else None


class Trail:
    """The TCP trail (world frame): a growing list of coloured segments drawn as a few nodes.

    Segments live in arrays; :meth:`show` draws the first ``n``. Full chunks of
    :data:`TRAIL_CHUNK` segments are sent once, only the last, open chunk is re-sent as it grows,
    so a long layer costs a few hundred nodes, not one per frame.
    """

    def __init__(self, scene, name: str = "/trail") -> None:
        self.scene = scene
        self.name = name
        self.seg = np.zeros((0, 2, 3), np.float32)
        self.col = np.zeros((0, 2, 3), np.uint8)
        self._n_alloc = 0
        self.n_total = 0
        self.n_shown = 0
        self._chunks: list = []
        self.visible = True

    def set_segments(self, seg: np.ndarray, col: np.ndarray) -> None:
        """Replace all segments (hidden until :meth:`show`)."""
        self.clear()
        self.seg = np.asarray(seg, np.float32) + np.array([0, 0, TRAIL_LIFT], np.float32)
        self.col = np.ascontiguousarray(col, np.uint8)
        self.n_total = self._n_alloc = len(self.seg)

    def append(self, seg: np.ndarray, col: np.ndarray) -> None:
        """Add segments at the end (live mode); shown at once."""
        k = len(seg)
        if k == 0:
            return
        if self.n_total + k > self._n_alloc:
            cap = max(1024, 2 * (self.n_total + k))
            s2 = np.zeros((cap, 2, 3), np.float32)
            c2 = np.zeros((cap, 2, 3), np.uint8)
            s2[: self.n_total], c2[: self.n_total] = self.seg[: self.n_total], self.col[: self.n_total]
            self.seg, self.col, self._n_alloc = s2, c2, cap
        self.seg[self.n_total : self.n_total + k] = np.asarray(seg, np.float32) + np.array(
            [0, 0, TRAIL_LIFT], np.float32
        )
        self.col[self.n_total : self.n_total + k] = col
        self.n_total += k
        self.show(self.n_total)

    def clear(self) -> None:
        for h, _ in self._chunks:
            h.remove()
        self._chunks = []
        self.n_shown = 0
        self.n_total = 0

    def show(self, n: int) -> None:
        """Draw the first ``n`` segments."""
        n = int(min(max(n, 0), self.n_total))
        if n == self.n_shown:
            return
        C = TRAIL_CHUNK
        need = (n + C - 1) // C
        while len(self._chunks) > need:
            self._chunks.pop()[0].remove()
        for c in range(need):
            want = min(C, n - c * C)
            if c < len(self._chunks) and self._chunks[c][1] == want:
                continue
            a = c * C
            h = self.scene.add_line_segments(
                f"{self.name}/{c}",
                self.seg[a : a + want],
                self.col[a : a + want],
                thickness=TRAIL_THICKNESS,
                visible=self.visible,
            )
            if c < len(self._chunks):
                self._chunks[c] = (h, want)
            else:
                self._chunks.append((h, want))
        self.n_shown = n

    def set_visible(self, on: bool) -> None:
        self.visible = on
        for h, _ in self._chunks:
            h.visible = on


# --- collision model ----------------------------------------------------------------------------------
def capsule_pose(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, xyz) of a capsule mesh made along z and centred (:func:`capsule_mesh`) whose axis
    runs from p0 to p1 (world frame, m)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    n = float(np.linalg.norm(d))
    z = d / n if n > 1e-12 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    return rotation_wxyz(np.column_stack((x, np.cross(z, x), z))), 0.5 * (p0 + p1)


def capsule_mesh(length: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (n, 3) and faces (m, 3) of a capsule along z, centred, its axis ``length`` long
    (sphere centre to sphere centre), ``radius`` (m)."""
    import trimesh  # a dependency of viser

    m = trimesh.creation.capsule(height=float(length), radius=float(radius), count=[16, 16])
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int32)


class CollisionView:
    """The planner's collision model (:class:`layla_planner.collision.CollisionModel`) drawn:
    its capsules posed by :func:`layla_planner.collision.capsule_segments` at the shown joints
    (the same function the check uses), its fixed boxes and mold surface, and a closest pair as
    a segment with its distance. Hidden until :meth:`set_visible` / :meth:`show_closest`; while
    hidden the capsules are not posed (no forward kinematics per frame)."""

    def __init__(self, scene, cm, name: str = "/collision", closest_name: str = "/closest") -> None:
        from layla_planner.collision import SURFACE

        self.cm = cm
        self.visible = False
        self.q: np.ndarray | None = None
        self.root = scene.add_frame(name, show_axes=False, visible=False)
        self.moving = []
        for cap in cm.capsules:
            v, f = capsule_mesh(float(np.linalg.norm(cap.p1 - cap.p0)), cap.radius)
            self.moving.append(
                scene.add_mesh_simple(
                    f"{name}/moving/{node_chunk(cap.name)}",
                    v,
                    f,
                    color=MOVING_BODY_COLOR,
                    opacity=BODY_OPACITY,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            )
        #: fixed body name → node name
        self.fixed: dict[str, str] = {}
        for b in cm.boxes:
            node = f"{name}/fixed/{node_chunk(b.name)}"
            wxyz, xyz = rotation_wxyz(b.R), np.asarray(b.c, float)
            scene.add_box(
                node,
                color=FIXED_BODY_COLOR,
                dimensions=tuple(2.0 * np.asarray(b.h, float)),
                opacity=BODY_OPACITY,
                wxyz=wxyz,
                position=xyz,
                cast_shadow=False,
                receive_shadow=False,
            )
            self.fixed[b.name] = node
        if cm.surface is not None:
            v, f = cm.surface.grid_mesh()
            node = f"{name}/fixed/{node_chunk(SURFACE)}"
            scene.add_mesh_simple(
                node, v, f, color=FIXED_BODY_COLOR, opacity=BODY_OPACITY, side="double", cast_shadow=False
            )
            self.fixed[SURFACE] = node
        self.closest_root = scene.add_frame(closest_name, show_axes=False, visible=False)
        self.segment = scene.add_line_segments(
            f"{closest_name}/segment", np.zeros((1, 2, 3), np.float32), CLOSEST_COLOR, thickness=CLOSEST_THICKNESS
        )
        self.label = scene.add_label(f"{closest_name}/label", "", anchor="bottom-center")
        self.closest: tuple | None = None

    def update(self, q: np.ndarray) -> None:
        """Pose the capsules at joints ``q`` (6,), rad (only while shown)."""
        q = np.asarray(q, float)
        self.q = q.copy()
        if not self.visible:
            return
        from layla_planner.collision import capsule_segments

        P0, P1 = capsule_segments(self.cm, q)
        for h, p0, p1 in zip(self.moving, P0, P1):
            h.wxyz, h.position = capsule_pose(p0, p1)

    def set_visible(self, on: bool) -> None:
        self.visible = bool(on)
        self.root.visible = self.visible
        if self.visible and self.q is not None:
            self.update(self.q)

    def show_closest(self, closest) -> None:
        """Draw a :class:`~layla_tools.viewer_timeline.ClosestPair` (None: hide the segment)."""
        if closest is self.closest:
            return
        self.closest = closest
        if closest is None:
            self.closest_root.visible = False
            return
        self.segment.points = np.stack((closest.a, closest.b))[None].astype(np.float32)
        mid = 0.5 * (np.asarray(closest.a) + np.asarray(closest.b))
        self.label.position = tuple(float(x) for x in mid)
        self.label.text = closest.text
        self.closest_root.visible = True

    def hide_closest(self) -> None:
        self.closest_root.visible = False
        self.closest = None
