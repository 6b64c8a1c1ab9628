"""The paper's own simulation figures (Tables 1 and 2) as data, and the text tables that put ours
beside them."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

from netfusion.montecarlo import Row


@dataclass(frozen=True)
class PaperFigure:
    """One cell of the paper's tables (its Kalman filter, 1000 runs)."""

    mean_iterations: float
    mean_distance_mm: float
    terminated: int | None = None
    mean_distance_at_limit_mm: float | None = None


# Table 1: two cameras; distance after the slash is for runs that hit the iteration limit.
PAPER_TABLE_1: dict[str, PaperFigure] = {
    "2px": PaperFigure(97, 6.4, 380, 7.5),
    "5px": PaperFigure(32, 6.9, 1000),
    "3mm": PaperFigure(92, 6.0, 573, 8.3),
    "5mm": PaperFigure(28, 6.6, 1000),
    "5px|5mm": PaperFigure(22, 6.9, 1000),
}

# Table 2: (cameras, criterion) -> mean iterations and mean distance; its two-camera column
# differs from Table 1 in the paper itself, and both are kept as printed.
PAPER_TABLE_2: dict[tuple[int, str], PaperFigure] = {
    (cams, crit): PaperFigure(its, dist)
    for crit, (its2, its3), (d2, d3) in (
        ("2px", (161, 196), (7.1, 6.0)),
        ("5px", (32, 84), (6.9, 5.4)),
        ("3mm", (138, 78), (7.0, 5.0)),
        ("5mm", (28, 19), (6.6, 5.6)),
        ("5px|5mm", (22, 19), (6.9, 5.7)),
    )
    for cams, its, dist in ((2, its2, d2), (3, its3, d3))
}

DEFECT_LABELS: dict[str, str] = {
    "none": "no defect",
    "same": "(a) same",
    "constant": "(b) constant",
    "noisy": "(c) noisy",
    "noisy-averaged": "(d) noisy-averaged",
    "dead": "dead",
    "drift": "drift",
}


def paper_figure(cameras: int, criterion: str) -> PaperFigure | None:
    """The paper's figure for a defect-free configuration: Table 1 for two cameras, else Table 2."""
    if cameras == 2 and criterion in PAPER_TABLE_1:
        return PAPER_TABLE_1[criterion]
    return PAPER_TABLE_2.get((cameras, criterion))


def with_paper(row: Row) -> Row:
    """The row with the paper's own figure attached where the paper gives one."""
    fig = paper_figure(row.cameras, row.criterion) if row.defect == "none" else None
    if fig is None:
        return row
    return replace(
        row,
        paper_terminated=fig.terminated,
        paper_mean_iterations=fig.mean_iterations,
        paper_mean_distance_mm=fig.mean_distance_mm,
    )


def _find(rows: Iterable[Row], **key: object) -> Row | None:
    return next((r for r in rows if all(getattr(r, k) == v for k, v in key.items())), None)


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None or math.isnan(value) else f"{value:.{digits}f}"


def _with_limit(mean: float | None, at_limit: float | None, digits: int) -> str:
    return _num(mean, digits) + ("" if at_limit is None else f" / {at_limit:.1f}")


def _distance(row: Row) -> str:
    return _with_limit(row.mean_distance_mm, row.mean_distance_at_limit_mm, 2)


def _paper_distance(fig: PaperFigure | None) -> str:
    return "-" if fig is None else _with_limit(fig.mean_distance_mm, fig.mean_distance_at_limit_mm, 1)


def grid(title: str, columns: Sequence[str], lines: Sequence[tuple[str, str, Sequence[str]]]) -> str:
    """A text table: a heading, then (group, source, cells) lines under the column names."""
    width = max(11, *(len(c) for c in columns), *(len(x) for _, _, cells in lines for x in cells))
    left = max(12, *(len(g) + 1 for g, _, _ in lines))
    head = f"{'':{left}}{'':11}" + "".join(f"{c:>{width + 2}}" for c in columns)
    body = []
    for i, (group, source, cells) in enumerate(lines):
        shown = group if i == 0 or lines[i - 1][0] != group else ""
        body.append(f"{shown:{left}}{source:11}" + "".join(f"{c:>{width + 2}}" for c in cells))
    return "\n".join([title, head, *body])


def table_1(rows: Sequence[Row], estimators: Sequence[str], criteria: Sequence[str]) -> str:
    """Table 1 (two cameras): terminated, mean iterations and mean distance per criterion."""
    lines: list[tuple[str, str, list[str]]] = []
    metrics = (
        ("terminated", lambda r: str(r.terminated), lambda f: _num(f and f.terminated, 0)),
        ("iterations", lambda r: _num(r.mean_iterations, 1), lambda f: _num(f and f.mean_iterations, 0)),
        ("distance mm", _distance, _paper_distance),
    )
    for label, ours, theirs in metrics:
        lines.append((label, "published", [theirs(PAPER_TABLE_1.get(c)) for c in criteria]))
        for est in estimators:
            found = [_find(rows, estimator=est, cameras=2, criterion=c, defect="none") for c in criteria]
            lines.append((label, est, [ours(r) if r else "-" for r in found]))
    runs = rows[0].runs if rows else 0
    title = (
        f"Table 1: 2 cameras, {runs} runs. Distance after '/' is for runs that hit the "
        "iteration limit; 'published' is the paper's Kalman filter."
    )
    return grid(title, criteria, lines)


def _pair(two: float | None, three: float | None, digits: int) -> str:
    if two is None or three is None or math.isnan(two) or math.isnan(three):
        return "-"
    diff = 100.0 * (three - two) / two if two else float("nan")
    return f"{two:.{digits}f}/{three:.{digits}f} {diff:+.0f}%"


def table_2(rows: Sequence[Row], estimators: Sequence[str], criteria: Sequence[str]) -> str:
    """Table 2: 2 vs 3 cameras, mean iterations and mean distance, with the difference in %."""
    lines: list[tuple[str, str, list[str]]] = []
    for label, attr, digits in (("iterations", "mean_iterations", 1), ("distance mm", "mean_distance_mm", 2)):
        published = []
        for c in criteria:
            two, three = PAPER_TABLE_2.get((2, c)), PAPER_TABLE_2.get((3, c))
            published.append(
                _pair(two and getattr(two, attr), three and getattr(three, attr), max(digits - 1, 0))
            )
        lines.append((label, "published", published))
        for est in estimators:
            cells = []
            for c in criteria:
                two = _find(rows, estimator=est, cameras=2, criterion=c, defect="none")
                three = _find(rows, estimator=est, cameras=3, criterion=c, defect="none")
                cells.append(_pair(two and getattr(two, attr), three and getattr(three, attr), digits))
            lines.append((label, est, cells))
    return grid("Table 2: 2 cameras / 3 cameras and the difference of 3 against 2.", criteria, lines)


def defects_table(rows: Sequence[Row], criteria: dict[str, str], defects: Sequence[str]) -> str:
    """Section 3.1 with three cameras, camera 0 defective: per estimator with its own criterion."""
    columns = [f"{est} {crit}" for est, crit in criteria.items()]
    lines: list[tuple[str, str, list[str]]] = []
    for defect in ("none", *defects):
        found = [
            _find(rows, estimator=est, cameras=3, criterion=crit, defect=defect)
            for est, crit in criteria.items()
        ]
        label = DEFECT_LABELS.get(defect, defect)
        lines.append((label, "terminated", [f"{r.terminated}/{r.runs}" if r else "-" for r in found]))
        lines.append((label, "iterations", [_num(r.mean_iterations, 1) if r else "-" for r in found]))
        lines.append((label, "distance", [_distance(r) if r else "-" for r in found]))
        lines.append((label, "diverged", [str(r.blocked) if r else "-" for r in found]))
    title = (
        "Camera defects (section 3.1), 3 cameras, the xz camera defective. Distance in mm after "
        "'/' for runs at the iteration limit; diverged: runs ending at the workspace limit."
    )
    return grid(title, columns, lines)
