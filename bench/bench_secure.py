"""What the secure profile costs one servo iteration: the same kinematic cell, open and secure.

Runs bench_cell's unpaced kinematic default scenario as separate processes, once on the open
profile and once as `netfusion up --secure` runs it (mutual TLS, per-identity access control,
the router's refusal log, the receivers' key checks), alternately `--runs` times each, and splits
every iteration from the recordings as bench_cell does.

    python bench/bench_secure.py [--runs 1]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from bench_cell import IterationTimes, paced_scenario, split_iterations

from agents.cell.runner import run_cell
from protocol import Keys
from recordings import read_json

ROOT = "benchsecure"


def run_once(secure: bool, run_dir: Path) -> list[IterationTimes]:
    outcome = run_cell(paced_scenario(0.0), run_dir, root=ROOT, secure=secure)
    if not outcome.success or outcome.recording is None:
        raise SystemExit(f"{'secure' if secure else 'open'} cell failed: {outcome.reason}")
    return split_iterations(read_json(outcome.recording), Keys(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1, help="cells of each profile")
    args = parser.parse_args()
    steps: dict[str, list[IterationTimes]] = {"open": [], "secure": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):
            for name in steps:
                steps[name] += run_once(name == "secure", Path(tmp, f"{name}{r}"))
    print(f"medians over iterations (ms): {', '.join(f'{n} {len(s)}' for n, s in steps.items())}")
    rows = {
        "measure round trip (all units)": lambda s: s.measure_ms,
        "move round trip": lambda s: s.move_ms,
        "iteration network overhead": lambda s: s.network_ms,
    }
    for row, of in rows.items():
        o, s = (statistics.median(of(x) for x in steps[n]) for n in ("open", "secure"))
        print(f"  {row:<32} open {o:7.3f}  secure {s:7.3f}  ratio {s / o:5.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
