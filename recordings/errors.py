"""The one error type the recordings package raises for bad files and misuse."""


class RecordingError(Exception):
    """A recording cannot be written or read (missing file, not MCAP, closed recorder...)."""
