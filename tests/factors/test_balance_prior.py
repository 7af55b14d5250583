"""BalancePrior: contract tests against PriorFactorVector / a linear factor, and bad input."""

import gtsam
import numpy as np
import pytest
from factor_contract import FactorContract
from gtsam.symbol_shorthand import S

from gpfactors.factors import BalancePrior


class TestSelectedComponents(FactorContract):
    def make_factor(self):
        return BalancePrior(S(0), 6, [4, 1, 5], [0.1, 0.3, 0.05])

    def equivalent_gtsam_factor(self, factor):
        Sel = np.zeros((3, 6))
        Sel[[0, 1, 2], [4, 1, 5]] = 1.0
        zero = gtsam.Values()
        zero.insert(S(0), np.zeros(6))
        jf = gtsam.JacobianFactor(S(0), Sel, np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas([0.1, 0.3, 0.05]))
        return gtsam.LinearContainerFactor(jf, zero)


class TestAllComponentsIsAPriorFactor(FactorContract):
    def make_factor(self):
        return BalancePrior(S(1), 3, [0, 1, 2], 0.2)

    def equivalent_gtsam_factor(self, factor):
        return gtsam.PriorFactorVector(S(1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.2))


@pytest.mark.parametrize(
    "args, match",
    [
        ((S(0), 4, [0, 4], 0.1), r"indices must be distinct and in \[0, 4\)"),
        ((S(0), 4, [1, 1], 0.1), "distinct"),
        ((S(0), 4, [], 0.1), "non-empty"),
        ((S(0), 4, [0.5], 0.1), "indices"),
        ((S(0), 4, [0, 1], [0.1, 0.0]), "sigmas must be positive"),
        ((S(0), 4, [0, 1], [0.1]), r"sigmas must have shape \(2,\)"),
        ((S(0), 0, [0], 0.1), "dim must be positive"),
    ],
)
def test_bad_input_names_the_argument(args, match):
    with pytest.raises(ValueError, match=match):
        BalancePrior(*args)
