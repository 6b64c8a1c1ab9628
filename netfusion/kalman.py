"""Linear Kalman filter of eq. (8), batched over any leading axes, in gain and information form.

Shapes: state x (..., n), covariance P (..., n, n), measurement matrix H (..., m, n), z (..., m),
R (..., m, m). Leading axes broadcast, so one call updates a thousand Monte Carlo runs at once.
"""

from __future__ import annotations

import numpy as np

from netfusion.smallmatrix import inv


def _t(a: np.ndarray) -> np.ndarray:
    return np.swapaxes(a, -1, -2)


def _mv(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", A, v)


def symmetrise(P: np.ndarray) -> np.ndarray:
    return 0.5 * (P + _t(P))


def predict(
    x: np.ndarray, P: np.ndarray, Q: np.ndarray, shift: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Random-walk plant x(k+1) = x(k) + shift + v, v ~ N(0, Q) (eq. 8, with a known input)."""
    return (x if shift is None else x + shift), P + Q


def update(
    x: np.ndarray, P: np.ndarray, H: np.ndarray, z: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Stacked measurement update z = H x + w, w ~ N(0, R) (eq. 8), Joseph form for stability."""
    S = H @ P @ _t(H) + R
    K = _t(np.linalg.solve(S, H @ P))  # P H^T S^-1, with S and P symmetric
    x_new = x + _mv(K, z - _mv(H, x))
    A = np.eye(x.shape[-1]) - K @ H
    return x_new, symmetrise(A @ P @ _t(A) + K @ R @ _t(K))


def information_contribution(H: np.ndarray, z: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One sensor's share of the update: (H^T R^-1 H, H^T R^-1 z), computable by the sensor itself."""
    RiH = inv(R) @ H
    return _t(H) @ RiH, np.einsum("...mi,...m->...i", RiH, z)


def information_update(
    x: np.ndarray, P: np.ndarray, info_matrix: np.ndarray, info_vector: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Update from summed contributions: P+^-1 = P^-1 + sum I_j, x+ = P+ (P^-1 x + sum i_j)."""
    Y = inv(P)
    P_new = symmetrise(inv(Y + info_matrix))
    return _mv(P_new, _mv(Y, x) + info_vector), P_new


def nis(x: np.ndarray, P: np.ndarray, H: np.ndarray, z: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Normalised innovation squared nu^T S^-1 nu of a measurement against the prior."""
    nu = z - _mv(H, x)
    S = H @ P @ _t(H) + R
    return np.einsum("...i,...ij,...j->...", nu, inv(S), nu)
