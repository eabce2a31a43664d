"""Small rigid-transform helpers (4×4 homogeneous matrices, metres, radians)."""

from __future__ import annotations

import numpy as np


def transform(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Homogeneous transform from a translation (m) and URDF roll-pitch-yaw (rad, fixed X-Y-Z)."""
    from scipy.spatial.transform import Rotation  # SciPy: imported where a rotation is converted

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of homogeneous transform(s) (..., 4, 4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def stack_product(left: np.ndarray | None, T: np.ndarray, right: np.ndarray | None = None) -> np.ndarray:
    """``left @ T @ right`` for a stack of matrices T (K, 4, 4) and single ones ``left``,
    ``right`` (4, 4) (None: the identity), evaluated as numpy does — (left @ T) @ right, the
    same dot products — but as one matrix product over the whole stack each: numpy multiplies
    a stack matrix by matrix (a BLAS call per pose, ~1 µs each, the planner's poses come by the
    thousand). left @ T is (Tᵀ leftᵀ)ᵀ with the stack's rows side by side; every product gave
    bit-identical values (checked on the planner's tool paths and random stacks)."""
    T = np.asarray(T, float)
    K = T.shape[0]
    if left is not None:
        T = (T.transpose(0, 2, 1).reshape(-1, 4) @ np.asarray(left, float).T).reshape(K, 4, 4).transpose(0, 2, 1)
    if right is not None:
        T = (T.reshape(-1, 4) @ np.asarray(right, float)).reshape(K, 4, 4)
    return np.ascontiguousarray(T)


def row_norms(v: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Euclidean norms along the last axis of v (..., d): the arithmetic of
    ``np.linalg.norm(v, axis=-1)`` (the square root of the summed squares, bit-identical)
    without its argument handling, which costs more than the norms of a few hundred vectors."""
    sq = v * v
    if sq.shape[-1] == 3:  # 3-vectors, the common case: the same (x² + y²) + z², without a reduction
        n = np.sqrt(sq[..., 0] + sq[..., 1] + sq[..., 2])
        return n[..., None] if keepdims else n
    return np.sqrt(np.add.reduce(sq, axis=-1, keepdims=True) if keepdims else np.add.reduce(sq, axis=-1))


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Transform points p (..., 3) by a single transform T (4, 4)."""
    return p @ T[:3, :3].T + T[:3, 3]


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (rad) of the relative rotation between rotation matrices (..., 3, 3)."""
    Rrel = np.swapaxes(Ra, -1, -2) @ Rb
    c = (np.trace(Rrel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def kuka_abc_from_matrix(R: np.ndarray) -> np.ndarray:
    """KUKA A, B, C angles (rad) of rotation matrices (..., 3, 3): R = Rz(A) · Ry(B) · Rx(C)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R)
    flat = R.reshape(-1, 3, 3)
    abc = Rotation.from_matrix(flat).as_euler("ZYX")
    return abc.reshape(R.shape[:-2] + (3,))
