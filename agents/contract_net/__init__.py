"""The Contract Net (FIPA SC00029H) as pure state machines: one import for both roles.

Initiator (manager): `ContractBook` with `TenderTerms`, transitions returning a `Step`.
Responder (sensor unit): `ContractSide` with its current `Ability`.
Bid evaluation: the `Evaluator` strategy, `QualityFirst` by default.
"""

from agents.contract_net.common import BOTH, Needs, Refusal, derive_id
from agents.contract_net.evaluator import QUALITY_FIRST, Evaluator, QualityFirst, Ranking, shortfall
from agents.contract_net.initiator import (
    MISFIT_REASON,
    Contract,
    ContractBook,
    ContractStatus,
    Round,
    RoundResult,
    Step,
    TenderTerms,
)
from agents.contract_net.responder import Ability, ContractSide, Held

__all__ = [
    "BOTH",
    "MISFIT_REASON",
    "QUALITY_FIRST",
    "Ability",
    "Contract",
    "ContractBook",
    "ContractSide",
    "ContractStatus",
    "Evaluator",
    "Held",
    "Needs",
    "QualityFirst",
    "Ranking",
    "Refusal",
    "Round",
    "RoundResult",
    "Step",
    "TenderTerms",
    "derive_id",
    "shortfall",
]
