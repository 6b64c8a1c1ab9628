"""MCAP recording of netfusion traffic: recorder, reader, recovery and sequence-gap check."""

from recordings.errors import RecordingError
from recordings.gaps import SequenceGaps, find_gaps, streams_with_gaps
from recordings.reader import (
    Record,
    RecoveryReport,
    read_json,
    read_records,
    recover,
    sequence_triples,
)
from recordings.writer import FRAME_HEADER_SUFFIX, TRANSFORM_TOPIC, ChannelKey, Recorder

__all__ = [
    "FRAME_HEADER_SUFFIX",
    "TRANSFORM_TOPIC",
    "ChannelKey",
    "Record",
    "Recorder",
    "RecordingError",
    "RecoveryReport",
    "SequenceGaps",
    "find_gaps",
    "read_json",
    "read_records",
    "recover",
    "sequence_triples",
    "streams_with_gaps",
]
