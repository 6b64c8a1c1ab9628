"""Figures like the paper's Figs. 1-3: end positions relative to the target, with 1-sigma ellipses."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed or wanted
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")
PLANES: tuple[tuple[str, tuple[int, int]], ...] = (("xy", (0, 1)), ("xz", (0, 2)), ("yz", (1, 2)))


def save_figure(fig: Figure, path: Path, title: str) -> Path:
    """Title, lay out and write a figure as PNG (creating its folder), then free it."""
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def sigma_ellipse(points: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """Centre, width, height (1-sigma, full axes) and angle (degrees) of 2D points' covariance."""
    centre = points.mean(axis=0)
    values, vectors = np.linalg.eigh(np.cov(points.T))
    width, height = 2.0 * np.sqrt(np.maximum(values[::-1], 0.0))
    angle = float(np.degrees(np.arctan2(vectors[1, -1], vectors[0, -1])))
    return centre, float(width), float(height), angle


def _plane(ax: Axes, name: str, axes: tuple[int, int], sets: Mapping[str, np.ndarray]) -> None:
    for (label, error), colour in zip(sets.items(), _COLOURS, strict=False):
        pts = error[:, axes]
        ax.scatter(pts[:, 0], pts[:, 1], s=3, alpha=0.3, color=colour)
        if len(pts) > 2:
            centre, w, h, angle = sigma_ellipse(pts)
            ax.add_patch(Ellipse(centre, w, h, angle=angle, fill=False, lw=2, color=colour, label=label))
    ax.plot(0, 0, "k+", ms=12)
    ax.set_xlabel(f"{name[0]} (mm)")
    ax.set_ylabel(f"{name[1]} (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)


def end_positions(path: Path, title: str, rows: Mapping[str, Mapping[str, np.ndarray]]) -> Path:
    """One row of xy, xz, yz panels per entry of `rows`; each panel overlays its labelled sets of
    final errors (N, 3), tool minus target in mm."""
    fig, axs = plt.subplots(len(rows), 3, figsize=(13, 4.2 * len(rows)), squeeze=False)
    for r, (row_title, sets) in enumerate(rows.items()):
        for c, (name, axes) in enumerate(PLANES):
            _plane(axs[r, c], name, axes, sets)
            axs[r, c].set_title(f"{row_title}: {name} plane")
        axs[r, 0].legend(loc="upper right", fontsize=8)
    return save_figure(fig, path, title)
