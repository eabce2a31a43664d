"""Analytic molds (cylinder, sphere, saddle) for tests: terraced three-column laminate files on
them, their STL meshes, and forward-kinematics figures of joint samples against the TRUE surface
(roller tilt off the true normal, TCP height above it). Shared by the offline planner tests
(test_curved_molds) and the end-to-end daemon tests (test_mold_daemon)."""

from __future__ import annotations

import numpy as np

from layla_planner.cell import default_cell
from layla_planner.kinematics import fk
from layla_planner.trajectory import DEPOSIT
from layla_planner.transforms import inverse

CELL = default_cell()
ROBOT = CELL.robot_model()
TERRACE_CELL = 0.006  # m


class Mold:
    """z = f(x, y) with its gradient (analytic)."""

    def __init__(self, name: str):
        self.name = name

    def f(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        u, v = x - 0.3, y - 0.2  # from the middle of the courses
        if self.name == "cylinder":  # R 0.25 m, axis along x at y = 0.2
            R = 0.25
            return np.sqrt(R * R - v**2) - R
        if self.name == "sphere":  # R 0.5 m, centre above (0.3, 0.2)
            R = 0.5
            return np.sqrt(R * R - u**2 - v**2) - R
        if self.name == "saddle":  # radii ±0.6 m
            return (u**2 - v**2) / (2 * 0.6)
        # the molds the first tests had not seen (#11: "checked on molds the tests have not seen")
        if self.name == "cone":  # apex 0.6 m off the courses' middle (−y), flanks at 1 : 0.3
            return -0.3 * (np.sqrt(u**2 + (v + 0.6) ** 2) - 0.6)
        if self.name == "ellipsoid":  # cap of semi-axes 0.6 × 0.45 m, 0.15 m tall
            return 0.15 * np.sqrt(np.maximum(1.0 - (u / 0.6) ** 2 - (v / 0.45) ** 2, 0.0)) - 0.15
        if self.name == "tilted":  # a plane sloping 14° in x, 8.5° in y
            return 0.25 * u - 0.15 * v
        if self.name == "wavy":  # waves of 6 mm along x (250 mm long) and 5 mm along y (300 mm)
            return 0.006 * np.sin(2 * np.pi * u / 0.25 + 0.5) + 0.005 * np.sin(2 * np.pi * v / 0.3)
        if self.name == "bowl":  # concave, radius 0.35 m
            return (u**2 + v**2) / (2 * 0.35)
        if self.name == "oblique":  # cylinder R 0.25 m, its axis at 30° to x through the middle
            d = -np.sin(np.radians(30.0)) * u + np.cos(np.radians(30.0)) * v
            return np.sqrt(0.25**2 - d**2) - 0.25
        if self.name == "ridge":  # a crest along x at y = 0.2 (radius 80 mm), flanks at 1 : 4
            return -0.25 * (np.sqrt(v**2 + 0.02**2) - 0.02)
        raise ValueError(f"no analytic mold {self.name!r}")

    def grad(self, x, y):
        h = 1e-6
        return ((self.f(x + h, y) - self.f(x - h, y)) / (2 * h), (self.f(x, y + h) - self.f(x, y - h)) / (2 * h))

    def normal(self, x, y):
        fx, fy = self.grad(x, y)
        n = np.stack((-fx, -fy, np.ones_like(fx)), axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def height_above(self, p):
        """Distance of points p (K, 3) above the surface (to first order: vertical gap × n_z)."""
        n = self.normal(p[:, 0], p[:, 1])
        return (p[:, 2] - self.f(p[:, 0], p[:, 1])) * n[:, 2]


def courses_xy(angle_deg: float, n: int = 9):
    """Parallel straight courses (in xy) across the middle of the mold, 20 mm apart, a waypoint
    every 5 mm."""
    a = np.radians(angle_deg)
    d = np.array([np.cos(a), np.sin(a)])
    lat = np.array([-d[1], d[0]])
    out = []
    for k in range(n):
        c = np.array([0.3, 0.2]) + (k - n // 2) * 0.02 * lat
        t = np.linspace(-0.14, 0.14, 57)
        out.append(c + t[:, None] * d)
    return out


PLIES = (0.0, 90.0, 45.0)


def write_laminate(path, mold: Mold, xys, normals: bool = False, terraces: bool = True, plies=PLIES):
    """Layer 1 holds the courses xys; further layers (the other plies, all on the mold) give the
    reconstruction the coverage a real laminate gives it."""
    lines = []
    layers = [xys] + [courses_xy(a) for a in plies[1:]]
    for la, group in enumerate(layers):
        lines.append(f"Layer {la + 1}")
        lines.extend(_course_lines(mold, group, normals, terraces))
    path.write_text("\n".join(lines) + "\n")
    return path


def _course_lines(mold, xys, normals, terraces):
    lines = []
    for k, xy in enumerate(xys):
        lines.append(f"Course {k + 1}")
        if terraces:
            cxy = (np.floor(xy / TERRACE_CELL) + 0.5) * TERRACE_CELL
            z = mold.f(cxy[:, 0], cxy[:, 1])
        else:
            z = mold.f(xy[:, 0], xy[:, 1])
        nrm = mold.normal(xy[:, 0], xy[:, 1])
        for i in range(len(xy)):
            row = [xy[i, 0], xy[i, 1], z[i]] + (list(nrm[i]) if normals else [])
            lines.append(" ".join(repr(float(v)) for v in row))
    return lines


def write_stl(path, mold: Mold, step: float = 0.004):
    import trimesh

    x = np.arange(-0.05, 0.65 + 1e-9, step)
    y = np.arange(-0.02, 0.42 + 1e-9, step)
    X, Y = np.meshgrid(x, y, indexing="ij")
    V = np.stack((X.ravel(), Y.ravel(), mold.f(X, Y).ravel()), axis=1)
    ny = len(y)
    i, j = np.meshgrid(np.arange(len(x) - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    F = np.concatenate((np.stack((a, a + ny, a + 1), 1), np.stack((a + 1, a + ny, a + ny + 1), 1)))
    trimesh.Trimesh(V, F, process=False).export(str(path))
    return path


def tool_on_mold(q: np.ndarray, mold: Mold, cell=None, robot=None):
    """TCP positions (K, 3) in the laminate frame, the roller's tilt off the TRUE normal (K,)
    (degrees; tool z against −n) and the TCP height above the true surface (K,) (m) of joint
    samples q (K, 6), by forward kinematics."""
    cell = cell or CELL
    T = inverse(cell.laminate_matrix()) @ fk(robot or ROBOT, q) @ cell.tcp_matrix()
    p, z = T[:, :3, 3], T[:, :3, 2]
    n_true = mold.normal(p[:, 0], p[:, 1])
    tilt = np.degrees(np.arccos(np.clip(np.sum(-z * n_true, axis=1), -1, 1)))
    return p, tilt, mold.height_above(p)


def measure(res, mold: Mold, true_xy: np.ndarray):
    """FK figures of a planned course against the true surface and curve."""
    traj = res.trajectory
    p, tilt, height = tool_on_mold(traj.q_array(), mold)
    ph = traj.phase_array()
    dep = ph == DEPOSIT
    vel = np.zeros_like(p)
    vel[1:-1] = (p[2:] - p[:-2]) / (2 * traj.dt)
    inner = dep.copy()
    inner[[0, -1]] = False
    inner[1:-1] &= dep[:-2] & dep[2:]
    sp = np.linalg.norm(vel[inner], axis=1)
    v = float(np.median(sp))
    # the true curve, densely (the designed course on the true surface)
    t = np.linspace(0, 1, 4000)[:, None]
    txy = true_xy[0] + t * (true_xy[-1] - true_xy[0])  # the courses are straight in xy
    curve = np.column_stack((txy, mold.f(txy[:, 0], txy[:, 1])))
    from layla_planner.verify import polyline_distance

    return dict(
        tilt=tilt[dep],
        height=height,
        dep=dep,
        phase=ph,
        off_curve=polyline_distance(p[dep], curve),
        speed=v,
        speed_err=float(np.max(np.abs(sp - v)) / v),
        # in-plane distance of the deposit ends from the first/last waypoint (heights: see above)
        start=np.linalg.norm(p[dep][0, :2] - curve[0, :2]),
        end=np.linalg.norm(p[dep][-1, :2] - curve[-1, :2]),
    )
