"""``exp_inplace`` (torch's vectorised exp for large arrays, numpy's for small ones) and the
unchecked batched means: the same numbers as numpy's ``exp`` and the checked ``mean``."""

import numpy as np
import pytest

from gpfactors.models.gp import prepared
from gpfactors.models.gp.numpy_kernels import NumpyLinear, NumpyRBF, NumpySum
from gpfactors.models.gp.predictor import ExactGPPredictor
from gpfactors.models.gp.prepared import EXP_TORCH_MIN_SIZE, exp_inplace


@pytest.mark.parametrize("shape", [(7,), (3, 5), (40, EXP_TORCH_MIN_SIZE // 10), (EXP_TORCH_MIN_SIZE + 3,)])
def test_exp_inplace_equals_numpy_exp_to_round_off(shape):
    rng = np.random.default_rng(0)
    a = rng.uniform(-745.0, 709.0, size=shape)
    a.reshape(-1)[:4] = [0.0, -1e-300, -800.0, 1.0]  # exact 1, underflow to 0
    want = np.exp(a)
    out = exp_inplace(a)
    assert out is a
    np.testing.assert_allclose(a, want, rtol=4e-16, atol=0)
    assert a.reshape(-1)[0] == 1.0 and a.reshape(-1)[2] == 0.0


def test_exp_inplace_on_a_view_changes_only_the_view():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(600, 8))
    before = base.copy()
    exp_inplace(base[:, :5])  # 3000 entries, strided: the torch path
    np.testing.assert_allclose(base[:, :5], np.exp(before[:, :5]), rtol=4e-16)
    np.testing.assert_array_equal(base[:, 5:], before[:, 5:])


def test_torch_and_numpy_paths_give_the_same_predictions():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(80, 4))
    Y = np.sin(X[:, :2]) + 0.01 * rng.normal(size=(80, 2))
    gp = ExactGPPredictor.from_data(NumpySum([NumpyRBF(np.full(4, 1.5), 0.8), NumpyLinear(np.full(5, 0.1))]),
                                    X, Y, 1e-2, np.ones(2))
    Z = rng.normal(size=(300, 4))  # 300 x 80 kernel entries: the torch path
    m_t, v_t = gp.mean_var(Z)
    saved = prepared.EXP_TORCH_MIN_SIZE
    try:
        prepared.EXP_TORCH_MIN_SIZE = 10 ** 12
        m_n, v_n = gp.mean_var(Z)
    finally:
        prepared.EXP_TORCH_MIN_SIZE = saved
    np.testing.assert_allclose(m_t, m_n, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(v_t, v_n, rtol=1e-12)
    np.testing.assert_array_equal(gp.mean_batch(Z), gp.mean(Z))
