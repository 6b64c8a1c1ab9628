"""The core is pure: importing every module of `netfusion` loads nothing of the shell or of I/O.

In a fresh interpreter (so nothing the test session imported counts) every module below
`netfusion/` is imported; then no module of the shell's packages (agents, sim, recordings,
protocol) and none of the I/O libraries (zenoh, cv2, pybullet, matplotlib, mcap and the rest of
the project's I/O dependencies) may be in `sys.modules`, as a top-level name or below one.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = (
    "agents", "sim", "recordings", "protocol",
    "zenoh", "cv2", "pybullet", "matplotlib", "mcap",
    "mcap_protobuf", "foxglove_schemas_protobuf", "yaml", "tqdm", "cryptography",
)
"""Top-level names the core must not load: the shell's packages and the I/O libraries."""

_PROBE = """
import importlib, json, pkgutil, sys
package = importlib.import_module(sys.argv[1])
names = sorted(m.name for m in pkgutil.walk_packages(package.__path__, sys.argv[1] + "."))
for name in names + sys.argv[2:]:
    importlib.import_module(name)
loaded = sorted({m.split(".")[0] for m in sys.modules})
print(json.dumps({"imported": names, "loaded": loaded}))
"""


def loaded_after_import(package: str, *extra: str) -> tuple[list[str], set[str]]:
    """Import every module of `package` (and `extra` ones) in a fresh interpreter: the modules
    imported, and the top-level names then in `sys.modules`."""
    run = subprocess.run([sys.executable, "-c", _PROBE, package, *extra], cwd=ROOT,
                         capture_output=True, text=True, timeout=120, check=True)
    out = json.loads(run.stdout)
    return out["imported"], set(out["loaded"])


def test_importing_the_core_loads_no_shell_and_no_io() -> None:
    imported, loaded = loaded_after_import("netfusion")
    assert "netfusion.servo" in imported and "netfusion.montecarlo" in imported
    assert loaded & set(FORBIDDEN) == set()


def test_the_probe_sees_a_forbidden_import() -> None:
    """The same probe, given one module of the shell, reports what it pulls in: the check can fail."""
    _, loaded = loaded_after_import("netfusion", "agents.io.zenoh_session")
    assert {"agents", "zenoh", "protocol"} <= loaded & set(FORBIDDEN)
