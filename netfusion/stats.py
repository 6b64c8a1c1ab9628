"""Small statistics the core needs without scipy."""

from __future__ import annotations

import math
from statistics import NormalDist


def chi2_quantile(dof: int, p: float) -> float:
    """The chi-square quantile at probability p for `dof` degrees of freedom: exact for 1 and 2,
    else the Wilson-Hilferty cube, slightly above it (under 2 % for p up to 0.999, 3.5 % at
    0.9999): a test built on it errs towards keeping a view."""
    if dof < 1 or not 0.0 < p < 1.0:
        raise ValueError(f"need dof >= 1 and 0 < p < 1, got {dof}, {p}")
    if dof == 1:
        return NormalDist().inv_cdf(0.5 + p / 2.0) ** 2
    if dof == 2:
        return -2.0 * math.log(1.0 - p)
    z = NormalDist().inv_cdf(p)
    h = 2.0 / (9.0 * dof)
    return dof * (1.0 - h + z * math.sqrt(h)) ** 3
