"""netfusion: the pure core of uncalibrated multi-camera visual servoing (no I/O)."""

from netfusion.servo import Command, Done, FusionServo, Move, Observation

__all__ = ["Command", "Done", "FusionServo", "Move", "Observation"]
