"""GTSAM factors with a batched fast path (see ``BatchedFactor`` for the contract)."""

from gpfactors.factors.base import BatchedFactor, key_name
from gpfactors.factors.protocols import GPPredictor

# concrete factors (foundation work) are imported below this line

__all__ = ["BatchedFactor", "GPPredictor", "key_name"]
