"""netfusion: the pure core of uncalibrated multi-camera visual servoing (no I/O).

The servo's names are loaded on first use, not on import: every process of a cell imports
`netfusion.errors`, and most (the router, the recorder, the units) never run the servo.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from netfusion.servo import Command, Done, FusionServo, Move, Observation

__all__ = ["Command", "Done", "FusionServo", "Move", "Observation"]


def __getattr__(name: str) -> Any:
    """`from netfusion import FusionServo` imports the servo then (PEP 562)."""
    if name in __all__:
        return getattr(import_module("netfusion.servo"), name)
    raise AttributeError(f"module 'netfusion' has no attribute {name!r}")
