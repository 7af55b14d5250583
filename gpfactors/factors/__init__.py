"""GTSAM factors with a batched fast path (see ``BatchedFactor`` for the contract).

``TorchFactor``, ``TorchResidual`` and ``torch_factor`` write factors as torch functions
(module ``gpfactors/factors/torch_factor.py``, which imports torch on first use only);
the package name ``gpfactors.factors.torch_factor`` is the decorator, so import the
module's other names with ``from gpfactors.factors.torch_factor import ...``.
"""

from gpfactors.factors.base import BatchedFactor, key_name
from gpfactors.factors.protocols import GPPredictor

from gpfactors.factors.balance_prior import BalancePrior
from gpfactors.factors.expected_balance import ExpectedBalanceFactor
from gpfactors.factors.gp_dynamics import GPDynamicsFactor
from gpfactors.factors.gp_observation import GPObservationFactor
from gpfactors.factors.imitation_dynamics import ImitationDynamicsFactor
from gpfactors.factors.linear_gaussian import LinearGaussianFactor
from gpfactors.factors.smoothness import SmoothnessFactor
from gpfactors.factors.torch_factor import TorchFactor, TorchResidual, torch_factor

__all__ = [
    "BalancePrior",
    "BatchedFactor",
    "ExpectedBalanceFactor",
    "GPDynamicsFactor",
    "GPObservationFactor",
    "GPPredictor",
    "ImitationDynamicsFactor",
    "LinearGaussianFactor",
    "SmoothnessFactor",
    "TorchFactor",
    "TorchResidual",
    "key_name",
    "torch_factor",
]

