"""GTSAM factors with a batched fast path (see ``BatchedFactor`` for the contract)."""

from gpfactors.factors.base import BatchedFactor, key_name

__all__ = ["BatchedFactor", "key_name"]
