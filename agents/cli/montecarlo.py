"""`netfusion montecarlo`: the paper's simulation tables, for its estimator and netfusion's.

Every field of the simulation set-up is a flag; its help says whether the value is the paper's,
reconstructed from the unreadable parts, or netfusion's own.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, get_args

import numpy as np
from pydantic import BaseModel, ValidationError
from tqdm import tqdm

from netfusion import report
from netfusion.errors import ConfigError
from netfusion.estimators import (
    Estimator,
    NetfusionFilterConfig,
    PaperFilterConfig,
)
from netfusion.montecarlo import (
    DEFECTS,
    Defect,
    Mapper,
    MonteCarloConfig,
    Outcome,
    Pass,
    Row,
    passes,
    run_passes,
)
from netfusion.termination import PAPER_CRITERIA, parse_criterion

ESTIMATORS = ("paper", "netfusion")
# Which criterion each estimator's defect table and figures use.
OWN_CRITERION = {"paper": "5px|5mm", "netfusion": "est1.5mm"}
# Flags for the estimators: (flag, config class, field).
FILTER_FLAGS: tuple[tuple[str, type[BaseModel], str], ...] = (
    ("paper-gain", PaperFilterConfig, "gain"),
    ("paper-q", PaperFilterConfig, "q"),
    ("paper-r", PaperFilterConfig, "r"),
    ("paper-p0", PaperFilterConfig, "p0"),
    ("nf-gain", NetfusionFilterConfig, "gain"),
    ("nf-p0", NetfusionFilterConfig, "p0"),
    ("nf-q-motion", NetfusionFilterConfig, "q_motion"),
    ("nf-gate", NetfusionFilterConfig, "gate"),
    ("nf-misfit-limit", NetfusionFilterConfig, "misfit_limit"),
    ("nf-forgetting", NetfusionFilterConfig, "forgetting"),
)


def _usable_cpus() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _field_flag(parser: argparse._ArgumentGroup, model: type[BaseModel], name: str, flag: str) -> None:
    info = model.model_fields[name]
    choices = get_args(info.annotation) or None
    kind = info.annotation if info.annotation in (int, float) else str
    parser.add_argument(
        f"--{flag}",
        dest=f"{model.__name__}.{name}",
        type=kind,
        choices=choices,
        metavar=None if choices else kind.__name__.upper(),
        default=info.default,
        # argparse expands %-formats in help: a description's "0.1 %" must stay text
        help=f"{info.description or name} [default: {info.default}]".replace("%", "%%"),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sim = parser.add_argument_group("simulation set-up (section 3)")
    for name in MonteCarloConfig.model_fields:
        _field_flag(sim, MonteCarloConfig, name, name.replace("_", "-"))
    what = parser.add_argument_group("what to run")
    what.add_argument("--estimators", default="paper,netfusion",
                      help="comma list of: paper, netfusion (default both)")
    what.add_argument("--cameras", default="2,3",
                      help="comma list of camera counts, 2 or 3 (default 2,3: Table 2)")
    what.add_argument(
        "--criteria",
        default=",".join(PAPER_CRITERIA),
        help="comma list of termination criteria, e.g. 2px, 5mm, 5px|5mm [default: the paper's five]",
    )
    what.add_argument(
        "--own-criterion",
        default=OWN_CRITERION["netfusion"],
        help=f"netfusion's criterion, shown as an extra column and used in its defect table "
        f"(default {OWN_CRITERION['netfusion']})",
    )
    what.add_argument(
        "--defects",
        default=",".join(DEFECTS),
        help="comma list of camera defects run with 3 cameras ('' for none; default all): "
        + ", ".join(DEFECTS),
    )
    what.add_argument(
        "--workers",
        type=int,
        default=_usable_cpus(),
        metavar="N",
        help="processes simulating passes at once; the figures do not depend on it "
        "[default: the CPUs this process may use]",
    )
    filters = parser.add_argument_group("estimators")
    for flag, model, name in FILTER_FLAGS:
        _field_flag(filters, model, name, flag)
    filters.add_argument(
        "--nf-no-refine", action="store_true", help="netfusion: learn projections from test moves only"
    )
    out = parser.add_argument_group("output")
    out.add_argument("--json", type=Path, metavar="PATH", help="write every figure to this JSON file")
    out.add_argument("--plot", type=Path, metavar="DIR", help="write PNG figures like Figs. 1-3 here")
    out.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _split(text: str) -> list[str]:
    return [p.strip() for p in text.split(",") if p.strip()]


def _model(model: type[BaseModel], args: argparse.Namespace, **extra: Any) -> Any:
    prefix = f"{model.__name__}."
    values = {k.removeprefix(prefix): v for k, v in vars(args).items() if k.startswith(prefix)}
    try:
        return model(**values, **extra)
    except ValidationError as e:
        problems = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
        raise ConfigError(f"bad {model.__name__}: {problems}") from None


def _estimators(args: argparse.Namespace) -> dict[str, Estimator]:
    names = _split(args.estimators)
    unknown = sorted(set(names) - set(ESTIMATORS))
    if unknown or not names:
        raise ConfigError(f"--estimators takes {', '.join(ESTIMATORS)}; got {args.estimators!r}")
    configs = {
        "paper": lambda: _model(PaperFilterConfig, args),
        "netfusion": lambda: _model(NetfusionFilterConfig, args, refine=not args.nf_no_refine),
    }
    return {n: configs[n]().build() for n in ESTIMATORS if n in names}


def _cameras(text: str) -> list[int]:
    try:
        counts = sorted({int(p) for p in _split(text)})
    except ValueError:
        raise ConfigError(f"--cameras takes camera counts such as 2,3; got {text!r}") from None
    if not counts or any(c not in (2, 3) for c in counts):
        raise ConfigError(f"--cameras: the paper's set-up has 2 or 3 cameras; got {text!r}")
    return counts


def _defects(text: str) -> list[Defect]:
    names = _split(text)
    unknown = [n for n in names if n not in DEFECTS]
    if unknown:
        raise ConfigError(f"unknown defect(s) {', '.join(unknown)}: choose from {', '.join(DEFECTS)}")
    return [d for d in DEFECTS if d in names]


def _progress(total: int, enabled: bool) -> Callable[[str], None]:
    bar = tqdm(total=total, file=sys.stderr, unit="pass", disable=None if enabled else True, leave=False)

    def step(message: str) -> None:
        bar.set_postfix_str(message)
        bar.update()
        if bar.n >= bar.total:
            bar.close()

    return step


@contextmanager
def _mapper(workers: int) -> Iterator[Mapper]:
    """`map` over worker processes (forked where possible: they start with this one's modules)."""
    if workers <= 1:
        yield map
        return
    start = "fork" if "fork" in multiprocessing.get_all_start_methods() else None
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(start)) as pool:
        yield pool.map


def _figures(
    directory: Path,
    outcomes: dict[tuple[str, int, str, str], Outcome],
    own: dict[str, str],
    cameras: list[int],
    defects: list[Defect],
) -> list[Path]:
    from agents.cli import plots  # matplotlib: paid only when figures are drawn

    written = []
    rows = {
        f"{est} ({crit})": dict(
            _drawn(f"{J} cameras", outcomes[(est, J, crit, "none")])
            for J in sorted({*cameras, *([3] if defects else [])})
        )
        for est, crit in own.items()
    }
    written.append(
        plots.end_positions(directory / "fig1_2_cameras.png", "End positions, 2 vs 3 cameras", rows)
    )
    if defects:
        rows = {
            f"{est} ({crit})": dict(
                _drawn(report.DEFECT_LABELS[d], outcomes[(est, 3, crit, d)]) for d in ("none", *defects)
            )
            for est, crit in own.items()
        }
        written.append(plots.end_positions(directory / "fig3_defects.png", "Camera defects, 3 cameras", rows))
    return written


def _drawn(label: str, outcome: Outcome) -> tuple[str, np.ndarray]:
    """Diverged runs would stretch the axes over the whole workspace: they are counted, not drawn."""
    lost = int(outcome.blocked.sum())
    return (f"{label} ({lost} diverged, not drawn)" if lost else label), outcome.error_mm[~outcome.blocked]


@dataclass(frozen=True)
class Plan:
    """What a `netfusion montecarlo` command line asks for, ready to run."""

    config: MonteCarloConfig
    estimators: dict[str, Estimator]
    cameras: list[int]
    defects: list[Defect]
    shown: list[str]  # criteria in the tables, in order
    own: dict[str, str]  # estimator -> its criterion, for the defect table and figures
    passes: list[Pass]


def plan(args: argparse.Namespace) -> Plan:
    config: MonteCarloConfig = _model(MonteCarloConfig, args)
    estimators = _estimators(args)
    cameras = _cameras(args.cameras)
    defects = _defects(args.defects)
    extra = [args.own_criterion] if "netfusion" in estimators else []
    names = list(dict.fromkeys([*_split(args.criteria), *extra]))
    if not names:
        raise ConfigError("--criteria: give at least one termination criterion")
    criteria = {n: parse_criterion(n, max_iterations=config.max_iterations) for n in names}
    own = {e: (args.own_criterion if e == "netfusion" else OWN_CRITERION[e]) for e in estimators}
    own_criteria = {c: parse_criterion(c, max_iterations=config.max_iterations) for c in own.values()}
    if args.plot:  # the figures show each estimator with its own criterion
        criteria = criteria | own_criteria
    todo = passes(estimators, cameras=cameras, criteria=criteria)
    for name, estimator in estimators.items() if defects else ():
        # The defect table reads each estimator with its own criterion only, and so is it simulated.
        todo += passes(
            {name: estimator},
            cameras=[3],
            criteria={own[name]: own_criteria[own[name]]},
            defects=[*(["none"] if 3 not in cameras else []), *defects],
        )
    shown = [n for n in names if n in criteria]
    return Plan(config, estimators, cameras, defects, shown, own, todo)


def run(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise ConfigError(f"--workers takes a count of processes, at least 1; got {args.workers}")
    p = plan(args)
    config, estimators, cameras, defects, own = p.config, p.estimators, p.cameras, p.defects, p.own
    progress = _progress(len(p.passes), not args.no_progress)

    started = time.perf_counter()
    with _mapper(min(args.workers, len(p.passes))) as mapper:
        rows, outcomes = run_passes(config, p.passes, progress=progress, mapper=mapper)
    elapsed = time.perf_counter() - started
    rows = [report.with_paper(r) for r in rows]

    print(
        f"netfusion montecarlo: {config.runs} runs per configuration, seed {config.seed}, "
        f"{config.camera_model} cameras, {elapsed:.1f} s\n"
    )
    if 2 in cameras:
        print(report.table_1(rows, list(estimators), p.shown), end="\n\n")
    if cameras == [2, 3]:
        print(report.table_2(rows, list(estimators), p.shown), end="\n\n")
    if defects:
        print(report.defects_table(rows, own, defects))
    if args.json:
        _write_json(args.json, config, estimators, rows, elapsed)
        print(f"\nwrote {args.json}")
    if args.plot:
        try:
            written = _figures(args.plot, outcomes, own, cameras, defects)
        except OSError as e:
            raise ConfigError(f"cannot write --plot {args.plot}: {e.strerror}") from None
        print("\n".join(f"wrote {p}" for p in written))
    return 0


def _write_json(
    path: Path, config: MonteCarloConfig, estimators: dict[str, Estimator], rows: list[Row], elapsed: float
) -> None:
    doc = {
        "config": config.model_dump(),
        "estimators": {n: e.config.model_dump() for n, e in estimators.items()},
        "seconds": elapsed,
        "rows": [{k: _plain(v) for k, v in asdict(r).items()} for r in rows],
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=1, allow_nan=False))
    except OSError as e:
        raise ConfigError(f"cannot write --json {path}: {e.strerror}") from None


def _plain(value: Any) -> Any:
    """JSON has no NaN: a figure that does not exist (no run terminated) is null."""
    if isinstance(value, float | np.floating) and not np.isfinite(value):
        return None
    return value
