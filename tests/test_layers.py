"""The layers of the README's Architecture table: each imports only the layers above it.

Every module of `protocol`, `sim` and `recordings` is imported in a fresh interpreter (the probe
of tests/core/test_core_imports_no_io.py, whose own test shows it sees a forbidden import); the
packages below the layer and the libraries of the shell must then be absent from `sys.modules`.
(The core's own check, with the I/O libraries, is in tests/core/.)
"""

from __future__ import annotations

import pytest

from tests.core.test_core_imports_no_io import loaded_after_import

BELOW = {
    "protocol": {"netfusion", "sim", "recordings", "agents", "zenoh", "cv2", "pybullet", "mcap"},
    "sim": {"recordings", "agents", "zenoh", "mcap", "matplotlib"},
    "recordings": {"sim", "agents", "zenoh", "cv2", "pybullet", "matplotlib"},
}
"""What each layer must not load: the layers below it and the I/O it has no business with."""


@pytest.mark.parametrize("package", sorted(BELOW))
def test_a_layer_loads_nothing_below_it(package: str) -> None:
    imported, loaded = loaded_after_import(package)
    assert imported  # the walk found the layer's modules
    assert loaded & BELOW[package] == set()
