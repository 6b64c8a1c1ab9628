"""Closed-form inverses of stacks of 2x2 and 3x3 matrices.

numpy's batched LAPACK calls cost about a microsecond per tiny matrix; a thousand Monte Carlo
runs times a few cameras per iteration make that the whole budget, so the sizes the filter uses
everywhere are inverted by cofactors.
"""

from __future__ import annotations

import numpy as np


def inv(A: np.ndarray) -> np.ndarray:
    """Inverse of (..., n, n); closed form for n = 2 and 3, LAPACK otherwise."""
    n = A.shape[-1]
    if n == 2:
        a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
        adj = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2)
        return adj / (a * d - b * c)[..., None, None]
    if n == 3:
        adj = np.empty_like(A, dtype=float)
        for i in range(3):
            for j in range(3):
                r0, r1 = [k for k in range(3) if k != j]
                c0, c1 = [k for k in range(3) if k != i]
                sign = -1.0 if (i + j) % 2 else 1.0
                adj[..., i, j] = sign * (A[..., r0, c0] * A[..., r1, c1] - A[..., r0, c1] * A[..., r1, c0])
        return adj / det3(A)[..., None, None]
    return np.linalg.inv(A)


def det3(A: np.ndarray) -> np.ndarray:
    """Determinant of a (..., 3, 3) stack by cofactors of the first row."""
    a = A
    return (
        a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
        - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
        + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
    )


def positive_definite_above(A: np.ndarray, floor: float) -> np.ndarray:
    """Whether every eigenvalue of the symmetric 3x3 stack exceeds `floor` (Sylvester on A - floor I)."""
    B = A - floor * np.eye(3)
    m1 = B[..., 0, 0]
    m2 = B[..., 0, 0] * B[..., 1, 1] - B[..., 0, 1] * B[..., 1, 0]
    return (m1 > 0) & (m2 > 0) & (det3(B) > 0)
