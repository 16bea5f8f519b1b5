"""Rigid-body geometry in the plane and in space, shaped for small arrays on the hot path.

A pose is (p, S): the position of A's origin in B's frame and the rotation from A to B. Rotation
increments are twists in B's frame: ``S <- exp(omega) S``.
"""

from __future__ import annotations

import numpy as np


class Planar:
    dim, dof, rot_dof = 2, 3, 1

    @staticmethod
    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """z component of a x b, over the last axis; keeps a trailing axis of length 1."""
        return (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])[..., None]

    @staticmethod
    def exp(omega: np.ndarray) -> np.ndarray:
        """Rotation matrices for angles omega[..., 0]."""
        c, s = np.cos(omega[..., 0]), np.sin(omega[..., 0])
        return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)

    @staticmethod
    def quaternion(S: np.ndarray) -> np.ndarray:
        theta = np.arctan2(S[..., 1, 0], S[..., 0, 0])
        z = np.zeros_like(theta)
        return np.stack([z, z, np.sin(theta / 2), np.cos(theta / 2)], -1)

    @staticmethod
    def lift(v: np.ndarray) -> np.ndarray:
        """A 2-D vector as 3-D (z = 0)."""
        return np.concatenate([v, np.zeros(v.shape[:-1] + (1,))], -1)

    @staticmethod
    def lift_moment(m: np.ndarray) -> np.ndarray:
        """A planar moment (z only) as a 3-D moment."""
        z = np.zeros(m.shape[:-1] + (2,))
        return np.concatenate([z, m], -1)


class Spatial:
    dim, dof, rot_dof = 3, 6, 3

    @staticmethod
    def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.cross(a, b)

    @staticmethod
    def exp(omega: np.ndarray) -> np.ndarray:
        """Rodrigues' formula, batched over leading axes; exact at small angles too."""
        theta2 = np.sum(omega * omega, -1)[..., None, None]
        theta = np.sqrt(theta2)
        small = theta2 < 1e-16
        safe = np.where(small, 1.0, theta)
        a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
        b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
        x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
        o = np.zeros_like(x)
        K = np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)
        eye = np.broadcast_to(np.eye(3), K.shape)
        return eye + a * K + b * (K @ K)

    @staticmethod
    def quaternion(S: np.ndarray) -> np.ndarray:
        """xyzw quaternions of rotation matrices (Shepperd's method, batched)."""
        m = np.asarray(S)
        tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
        cands = np.stack(
            [
                np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + tr], -1),
                np.stack([1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
                np.stack([m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
                np.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr, m[..., 1, 0] - m[..., 0, 1]], -1),
            ],
            -2,
        )
        diag = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
        best = np.argmax(diag, -1)
        q = np.take_along_axis(cands, best[..., None, None], -2)[..., 0, :]
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return q * np.where(q[..., 3:4] < 0, -1.0, 1.0)

    @staticmethod
    def lift(v: np.ndarray) -> np.ndarray:
        return v

    @staticmethod
    def lift_moment(m: np.ndarray) -> np.ndarray:
        return m


def geometry_for(planar: bool) -> type[Planar] | type[Spatial]:
    return Planar if planar else Spatial
