"""The clock that decides deadlines and frame freshness does not step with the wall clock."""

from __future__ import annotations

import itertools
import time

import pytest

from agents.io.clock import steady_ns


def test_steady_time_reads_like_wall_time_and_never_goes_back() -> None:
    # A date, as stamps are read (2020 or later). Not the wall clock's reading: this machine's
    # wall clock was seen stepped by 12 s against the monotonic one over 10 minutes.
    assert steady_ns() > 1_577_836_800 * 10**9
    reads = [steady_ns() for _ in range(10_000)]
    assert all(b >= a for a, b in itertools.pairwise(reads))


def test_a_wall_clock_stepped_back_does_not_move_steady_time(monkeypatch: pytest.MonkeyPatch) -> None:
    before = steady_ns()
    real = time.time_ns
    monkeypatch.setattr(time, "time_ns", lambda: real() - 3_600 * 10**9)  # an hour back
    after = steady_ns()
    assert after >= before and after - before < 10**9
