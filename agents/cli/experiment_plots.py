"""Figures of a repeated experiment, like the paper's Figs. 4 and 5: where the runs ended relative
to the goal, and the tool's path as each camera saw it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed or wanted
import matplotlib.pyplot as plt
import numpy as np

from agents.cli.plots import end_positions, save_figure

# one run in one view: the tool's and the target's image positions (K, 2) at each fusion step
ViewPath = tuple[np.ndarray, np.ndarray]


def end_points(path: Path, title: str, offsets_mm: np.ndarray) -> Path:
    """Fig. 4: final tool position minus goal (N, 3) in the xy, xz and yz planes, 1-sigma ellipse."""
    offsets = np.asarray(offsets_mm, dtype=float).reshape(-1, 3)
    return end_positions(path, title, {"end - goal": {f"{len(offsets)} runs": offsets}})


def view_paths(
    path: Path,
    title: str,
    paths: Mapping[str, Sequence[ViewPath]],
) -> Path:
    """Fig. 5: one panel per camera with every run's tool path (o start, x end) and the target's
    tracked positions, in image coordinates (v down), zoomed to the paths."""
    cameras = sorted(paths)
    if not cameras:
        raise ValueError("no camera paths to plot")
    cols = min(3, len(cameras))
    rows = -(-len(cameras) // cols)
    fig, axs = plt.subplots(rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False)
    for ax in axs.flat[len(cameras):]:
        ax.set_visible(False)
    for ax, cam in zip(axs.flat, cameras, strict=False):
        colours = plt.cm.viridis(np.linspace(0, 1, max(len(paths[cam]), 1)))
        for (tool, target), colour in zip(paths[cam], colours, strict=False):
            tool, target = np.asarray(tool).reshape(-1, 2), np.asarray(target).reshape(-1, 2)
            if len(tool):
                ax.plot(tool[:, 0], tool[:, 1], "-", lw=0.8, alpha=0.7, color=colour)
                ax.plot(*tool[0], "o", ms=3, color=colour)
                ax.plot(*tool[-1], "x", ms=5, color=colour)
            if len(target):
                ax.scatter(target[:, 0], target[:, 1], s=2, color="tab:red", alpha=0.4)
        ax.invert_yaxis()
        ax.set_title(f"{cam}: tool path (red: target)")
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
    return save_figure(fig, path, title)
