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
        return _inv3(A)
    return np.linalg.inv(A)


def _cofactor_indices() -> tuple[tuple[int, int, int, int], ...]:
    """Per entry (i, j) of the adjugate, in row-major order, the flat indices (r0c0, r1c1, r0c1,
    r1c0) of A whose products make its minor: rows other than j, columns other than i."""
    out = []
    for i in range(3):
        for j in range(3):
            r0, r1 = [k for k in range(3) if k != j]
            c0, c1 = [k for k in range(3) if k != i]
            out.append((3 * r0 + c0, 3 * r1 + c1, 3 * r0 + c1, 3 * r1 + c0))
    return tuple(out)


_COFACTORS = _cofactor_indices()


def _inv3(A: np.ndarray) -> np.ndarray:
    """Adjugate over determinant, on contiguous planes of A's nine entries (one per entry, so
    each product is one pass over the batch, not a strided one); the determinant is expanded
    along the first row from the same minors, the same products in the same order as det3."""
    batch = A.shape[:-2]
    a = np.ascontiguousarray(np.moveaxis(np.reshape(A, (*batch, 9)), -1, 0), dtype=float)
    adj = np.empty((9, *batch))
    for k, (p, q, r, s) in enumerate(_COFACTORS):
        np.subtract(a[p] * a[q], a[r] * a[s], out=adj[k, ...])
    det = a[0] * adj[0] - a[1] * adj[3] + a[2] * adj[6]
    adj[1::2] *= -1.0  # the cofactor signs (-1)^(i+j): odd flat index i*3+j
    adj /= det
    # C order, like every other array: matmul takes other (differently rounding) paths on others
    return np.ascontiguousarray(np.moveaxis(adj, 0, -1)).reshape(A.shape)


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
