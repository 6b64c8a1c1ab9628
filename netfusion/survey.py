"""The survey that lets a target named in one view be found in the others: known tool moves
before the servo, each view's pinhole fit to the tool's images there, and what is left of the
task once the other views have searched (pure: the manager moves the messages).

The fits' frame is the robot's, shifted so that the tool point's start is its origin: the points
are the executed moves summed (odometry), the pixels the tool point's images
(`netfusion.projective.fit_projective`, as the servo fits its views).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from netfusion.projective import ProjectiveModel, fit_projective


def survey_moves(positions_mm: Sequence[Sequence[float]]) -> list[np.ndarray]:
    """The displacements (mm) that visit `positions_mm` (about the start) in turn and come back
    to the start, so that the servo begins where the task did."""
    path = [np.zeros(3), *(np.asarray(p, dtype=float) for p in positions_mm), np.zeros(3)]
    return [b - a for a, b in itertools.pairwise(path) if np.any(b != a)]


def survey_fits(samples: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]], *,
                min_samples: int, min_spread_mm: float) -> dict[str, ProjectiveModel]:
    """Each view's pinhole fit to its (tool point mm, image px) samples, where one fits."""
    fits = {}
    for cam, pairs in samples.items():
        if len(pairs) < min_samples:
            continue
        points, pixels = (np.array(v, dtype=float) for v in zip(*pairs, strict=True))
        model = fit_projective(points, pixels, min_samples=min_samples, min_spread_mm=min_spread_mm)
        if model is not None:
            fits[cam] = model
    return fits


@dataclass(frozen=True)
class SearchVerdict:
    """The views that go on with the target (the named one and those that found it), and, where
    fewer than `min_views` do, why the task ends."""

    keep: tuple[str, ...]
    ended: str | None


def search_verdict(named: str, answers: Mapping[str, str | None], min_views: int) -> SearchVerdict:
    """`answers`: each searching view's failure ('' or None where it found the target). The task
    goes on with the named view and the finders while they are at least `min_views`."""
    keep = (named, *sorted(c for c, why in answers.items() if not why))
    if len(keep) >= min_views:
        return SearchVerdict(keep, None)
    misses = "; ".join(f"{c}: {why}" for c, why in sorted(answers.items()) if why) or "no other view"
    return SearchVerdict(keep, f"the target named in {named} was found in {len(keep) - 1} other "
                               f"view(s), the fusion needs {min_views} in all ({misses})")
