"""Bid evaluation for the Contract Net initiator: a replaceable strategy and the default one."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from agents.contract_net.common import Needs, Refusal
from protocol.contract_net import Propose, RefuseCode


@dataclass(frozen=True)
class Ranking:
    """Bids that can serve, best first, and the others with the reason each cannot."""

    fit: tuple[Propose, ...]
    unfit: tuple[tuple[Propose, str], ...] = ()


class Evaluator(Protocol):
    """Ranks the proposals of one round; must be a pure function of its arguments."""

    def rank(self, bids: Sequence[Propose], needs: Needs) -> Ranking:
        """Split `bids` into fit (best first) and unfit (with reasons)."""
        ...


_MISSING = {
    ("tool",): RefuseCode.NO_TOOL,
    ("target",): RefuseCode.NO_TARGET,
    ("tool", "target"): RefuseCode.NO_TOOL_OR_TARGET,
}


def shortfall(sees_tool: bool, sees_target: bool, needs: Needs) -> Refusal | None:
    """Why a view with this visibility cannot serve `needs`, or None if it can."""
    wanted = (("tool", needs.tool, sees_tool), ("target", needs.target, sees_target))
    missing = tuple(name for name, needed, seen in wanted if needed and not seen)
    if not missing:
        return None
    return Refusal(_MISSING[missing], f"does not see the {' or the '.join(missing)}")


@dataclass(frozen=True)
class QualityFirst:
    """Default: higher expected quality, then lower noise (unknown noise last), then unit id."""

    def rank(self, bids: Sequence[Propose], needs: Needs) -> Ranking:
        """Rank the bids that see what `needs` asks for; the rest are unfit."""
        fit: list[Propose] = []
        unfit: list[tuple[Propose, str]] = []
        for bid in bids:
            why = shortfall(bid.sees_tool, bid.sees_target, needs)
            if why is None:
                fit.append(bid)
            else:
                unfit.append((bid, why.reason))
        fit.sort(key=_quality_key)
        unfit.sort(key=lambda pair: pair[0].unit_id)
        return Ranking(fit=tuple(fit), unfit=tuple(unfit))


def _quality_key(bid: Propose) -> tuple[float, float, str]:
    noise = math.inf if bid.noise_px is None else bid.noise_px
    return (-bid.quality, noise, bid.unit_id)


QUALITY_FIRST = QualityFirst()


@dataclass(frozen=True)
class KnownFirst:
    """The views in `known` first, each group in `then`'s order: a standby that took a task over
    calls back the cameras the servo was fusing, whose projections it has learnt; a camera new
    to the servo would be taught with test moves again."""

    known: frozenset[str]
    then: Evaluator = QUALITY_FIRST

    def rank(self, bids: Sequence[Propose], needs: Needs) -> Ranking:
        base = self.then.rank(bids, needs)
        fit = sorted(base.fit, key=lambda bid: bid.camera_id not in self.known)  # stable
        return Ranking(fit=tuple(fit), unfit=base.unfit)
