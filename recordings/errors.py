"""The error types the recordings package raises for bad files and misuse."""


class RecordingError(Exception):
    """A recording cannot be written or read (missing file, not MCAP, closed recorder...)."""


class ChannelLimitError(RecordingError):
    """A message needs a new channel, but the recording already holds its maximum.

    Only this message is refused: the recorder goes on writing the channels it knows.
    """


class WriteFailedError(RecordingError):
    """Writing to the file failed (disk full, I/O error): the recorder takes nothing more.

    What reached the file before the failure stays there and can be recovered.
    """
