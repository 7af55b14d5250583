"""GTSAM factors with a batched fast path (see ``BatchedFactor`` for the contract)."""

from gpfactors.factors.base import BatchedFactor, key_name
from gpfactors.factors.protocols import GPPredictor

# concrete factors (foundation work) are imported below this line
from gpfactors.factors.balance_prior import BalancePrior
from gpfactors.factors.gp_dynamics import GPDynamicsFactor
from gpfactors.factors.gp_observation import GPObservationFactor
from gpfactors.factors.linear_gaussian import LinearGaussianFactor
from gpfactors.factors.smoothness import SmoothnessFactor

__all__ = [
    "BalancePrior",
    "BatchedFactor",
    "GPDynamicsFactor",
    "GPObservationFactor",
    "GPPredictor",
    "LinearGaussianFactor",
    "SmoothnessFactor",
    "key_name",
]
