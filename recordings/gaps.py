"""Sequence-gap check over (topic, sender, seq) triples taken from message headers (pure)."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import pairwise


@dataclass(frozen=True)
class SequenceGaps:
    """What one sender's sequence on one topic looks like in a recording.

    `missing` holds inclusive (start, end) ranges rather than single numbers, so that a jump
    of a billion (a restarted sender) costs one tuple and not a billion integers.
    """

    topic: str
    sender: str
    first: int
    last: int
    received: int
    missing: tuple[tuple[int, int], ...]
    duplicates: tuple[int, ...]

    @property
    def missing_count(self) -> int:
        """How many numbers between first and last never arrived."""
        return sum(end - start + 1 for start, end in self.missing)

    def missing_numbers(self) -> list[int]:
        """The missing numbers one by one (use on small gaps only)."""
        return [n for start, end in self.missing for n in range(start, end + 1)]


def _missing_ranges(ordered_unique: list[int]) -> tuple[tuple[int, int], ...]:
    return tuple((a + 1, b - 1) for a, b in pairwise(ordered_unique) if b > a + 1)


def _duplicates(seqs: list[int]) -> tuple[int, ...]:
    seen: set[int] = set()
    repeated: set[int] = set()
    for s in seqs:
        (repeated if s in seen else seen).add(s)
    return tuple(sorted(repeated))


def find_gaps(triples: Iterable[tuple[str, str, int]]) -> dict[tuple[str, str], SequenceGaps]:
    """Per (topic, sender): the numbers missing between the first and last seq seen.

    Arrival order does not matter (a recording read in file order may interleave chunks);
    a seq that is not a non-negative int raises ValueError naming the offending triple.
    """
    streams: dict[tuple[str, str], list[int]] = defaultdict(list)
    for topic, sender, seq in triples:
        if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
            raise ValueError(f"seq must be a non-negative int: {(topic, sender, seq)!r}")
        streams[(topic, sender)].append(seq)
    report: dict[tuple[str, str], SequenceGaps] = {}
    for (topic, sender), seqs in streams.items():
        ordered = sorted(set(seqs))
        report[(topic, sender)] = SequenceGaps(
            topic=topic,
            sender=sender,
            first=ordered[0],
            last=ordered[-1],
            received=len(seqs),
            missing=_missing_ranges(ordered),
            duplicates=_duplicates(seqs),
        )
    return report


def streams_with_gaps(
    report: dict[tuple[str, str], SequenceGaps],
) -> dict[tuple[str, str], SequenceGaps]:
    """Only the streams that lost something."""
    return {key: gaps for key, gaps in report.items() if gaps.missing}
