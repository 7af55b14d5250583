"""SmoothnessFactor: contract tests against BetweenFactorVector and bad input."""

import gtsam
import numpy as np
import pytest
from factor_contract import FactorContract
from gtsam.symbol_shorthand import A

from gpfactors.factors import SmoothnessFactor

SIGMA = np.array([0.2, 0.5, 1.5])


class TestPerComponentSigma(FactorContract):
    def make_factor(self):
        return SmoothnessFactor(A(0), A(1), SIGMA)

    def equivalent_gtsam_factor(self, factor):
        return gtsam.BetweenFactorVector(A(0), A(1), np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas(SIGMA))


class TestScalarSigma(FactorContract):
    def make_factor(self):
        return SmoothnessFactor(A(3), A(4), 0.3, dim=2)

    def equivalent_gtsam_factor(self, factor):
        return gtsam.BetweenFactorVector(A(3), A(4), np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.3))


@pytest.mark.parametrize(
    "args, match",
    [
        ((A(0), A(0), 0.1, 2), "prev and next must differ"),
        ((A(0), A(1), 0.1), "sigma is a scalar, so the dimension must be given"),
        ((A(0), A(1), [0.1, -0.2]), "sigma must be positive"),
        ((A(0), A(1), [0.1, np.nan]), "sigma contains NaN"),
        ((A(0), A(1), [0.1, 0.2], 3), r"sigma must have shape \(3,\)"),
        ((A(0), A(1), 0.1, 0), "dim must be positive"),
    ],
)
def test_bad_input_names_the_argument(args, match):
    with pytest.raises(ValueError, match=match):
        SmoothnessFactor(*args)
