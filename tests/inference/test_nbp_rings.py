"""Ring messages of gtsam range factors and the importance-corrected beliefs built from them
(``NBPOptions(belief_correction=M)``, ``FactorView.ring_log_message``)."""

from __future__ import annotations

import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, L, P, X

from gpfactors.inference import nbp
from gpfactors.inference.belief_propagation import NBPOptions, NBPProblem
from gpfactors.inference.belief_propagation.ring_correction import KERNEL_SCALES, loo_kernel_scale, mixture_log_density
from gpfactors.inference.mixture import GaussianMixture

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import _range_only


def _ring_problem(kind: str):
    """A graph with one range factor (index 0) of each supported kind, plus priors."""
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.2)
    if kind == "Pose2":
        graph.add(gtsam.RangeFactor2D(X(0), L(0), 2.0, noise))
        graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(1.0, -0.5, 0.3),
                                         gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.05]))))
        initial.insert(X(0), gtsam.Pose2(1.0, -0.5, 0.3))
        initial.insert(L(0), np.zeros(2))
        return graph, initial, L(0), X(0)
    d = 3 if kind == "3d" else 2
    factor = gtsam.RangeFactor3 if d == 3 else gtsam.RangeFactor2
    graph.add(factor(P(0), B(0), 2.0, noise))
    graph.add(gtsam.PriorFactorVector(B(0), np.arange(1.0, d + 1.0), gtsam.noiseModel.Isotropic.Sigma(d, 0.1)))
    initial.insert(P(0), np.zeros(d))
    initial.insert(B(0), np.arange(1.0, d + 1.0))
    return graph, initial, P(0), B(0)


def _gtsam_log_message(factor, target, centre, x, source, charts):
    """``log mean_s exp(-error)`` from gtsam itself, one pair at a time."""
    out = []
    for xi in x:
        errs = []
        for u in source:
            v = gtsam.Values()
            v.insert(target, xi)
            if centre in charts:
                space, base = charts[centre]
                space.insert(v, centre, space.retract(base, u))
            else:
                v.insert(centre, u)
            errs.append(-factor.error(v))
        errs = np.array(errs)
        out.append(np.log(np.mean(np.exp(errs - errs.max()))) + errs.max())
    return np.array(out)


@pytest.mark.parametrize("kind", ["2d", "3d", "Pose2"])
def test_ring_log_message_matches_gtsam_error(kind):
    graph, initial, target, centre = _ring_problem(kind)
    problem = NBPProblem(graph, initial, NBPOptions(n_particles=50))
    view = problem.views[0]
    assert view.ring and target in view.sample_targets
    rng = np.random.default_rng(0)
    d = problem.dims[target]
    x = rng.normal(scale=1.5, size=(6, d))
    source = 0.2 * rng.standard_normal((7, problem.dims[centre]))
    if centre not in problem.charts:
        source = source + initial.atVector(centre)
    got = view.ring_log_message(target, x, source)
    want = _gtsam_log_message(graph.at(0), target, centre, x, source, problem.charts)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    if kind == "Pose2":  # the pose is no ring target
        with pytest.raises(ValueError, match="ring_log_message"):
            view.ring_log_message(centre, source, x)
    else:  # a point-to-point factor rings either key
        back = view.ring_log_message(centre, source, x)
        np.testing.assert_allclose(back, _gtsam_log_message(graph.at(0), centre, target, source, x, {}),
                                   rtol=1e-9, atol=1e-9)


def test_sparse_log_density_matches_dense_logpdf():
    rng = np.random.default_rng(1)
    t = rng.uniform(0.0, 2.0 * np.pi, 500)
    ring = GaussianMixture.kde(np.c_[np.cos(t), np.sin(t)] * 2.0, weights=rng.uniform(0.2, 1.0, 500), bandwidth=0.05)
    x = np.concatenate([rng.normal(scale=1.5, size=(300, 2)), ring.sample(300, rng), [[40.0, 40.0]]])
    np.testing.assert_allclose(mixture_log_density(ring, x), ring.logpdf(x), rtol=1e-9, atol=1e-8)


def _radial_moments(points, weights, centre):
    rho = np.linalg.norm(points - centre, axis=1)
    mean = weights @ rho
    return mean, np.sqrt(weights @ (rho - mean) ** 2)


def _single_ring(d: int, pose: bool):
    """P (or beacon L) under a weak prior, one range of 2 (sd 0.1) to a tightly known
    beacon / pose (sd 0.05): P's radius about it has sd sqrt(0.1^2 + 0.05^2) = 0.112 and
    mean ~2.006 (the rho^(d-1) shell)."""
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    centre = np.array([0.5, -0.5, 0.2][:d])
    target = L(0) if pose else P(0)
    graph.add(gtsam.PriorFactorVector(target, np.zeros(d), gtsam.noiseModel.Isotropic.Sigma(d, 5.0)))
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.1)
    if pose:
        x0 = gtsam.Pose2(centre[0], centre[1], 0.3)
        graph.add(gtsam.PriorFactorPose2(X(0), x0, gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.05]))))
        graph.add(gtsam.RangeFactor2D(X(0), target, 2.0, noise))
        initial.insert(X(0), x0)
    else:
        graph.add(gtsam.PriorFactorVector(B(0), centre, gtsam.noiseModel.Isotropic.Sigma(d, 0.05)))
        graph.add((gtsam.RangeFactor3 if d == 3 else gtsam.RangeFactor2)(target, B(0), 2.0, noise))
        initial.insert(B(0), centre)
    initial.insert(target, np.zeros(d))
    return graph, initial, target, centre


@pytest.mark.parametrize("d, pose", [(2, False), (3, False), (2, True)])
def test_ring_corrected_draws_have_the_ring_radial_profile(d, pose):
    # a wide message kernel (bandwidth 0.1: sd ~0.14 on a ring of radius 2) puts the belief's
    # draws 0.17-0.19 m wide about the centre; the correction's weights bring the weighted
    # draws (the corrected belief's component means) back to the ring's radial profile
    graph, initial, target, centre = _single_ring(d, pose)
    opts = NBPOptions(n_particles=1000, bandwidth=0.1, belief_correction=256, schedule="forward-backward")
    belief = nbp(graph, initial, options=opts, seed=3)[target]
    mean, sd = _radial_moments(belief.means, belief.weights, centre)
    assert abs(mean - 2.006) < 0.02, mean
    assert abs(sd / np.hypot(0.1, 0.05) - 1.0) < 0.06, sd
    _, sd_draws = _radial_moments(belief.means, np.full(belief.n_components, 1 / belief.n_components), centre)
    assert sd_draws > 0.15, sd_draws  # what the weights correct
    # the kernel, chosen by leave-one-out likelihood, is at most the product's
    assert np.sqrt(np.linalg.eigvalsh(belief.shared_covariance)).max() < 0.15


def test_two_beacon_belief_kl_and_mode_widths():
    # run_range_only's defaults (ring-corrected beliefs), 500 particles on a 121 x 121
    # grid, seed 0: KL <= 0.08 nats (0.41 without the correction), masses within 0.05,
    # each mode's sds within 20% of the reference's and its mean within 0.05
    f = _range_only.run_range_only(n_particles=500, seed=0, grid=121)
    assert f["belief_correction"] > 0
    assert f["kl"] < 0.08, f["kl"]
    assert f["mass_error"] < 0.05, f["mass_error"]
    for side in ("upper", "lower"):
        got, ref = np.array(f["mode_sd"][side]), np.array(f["reference_mode_sd"][side])
        np.testing.assert_array_less(np.abs(got / ref - 1.0), 0.2)
        dm = np.array(f["mode_mean"][side]) - np.array(f["reference_mode_mean"][side])
        assert np.max(np.abs(dm)) < 0.05, (side, dm)


def test_belief_correction_option_is_validated():
    with pytest.raises(ValueError, match="belief_correction"):
        NBPOptions(belief_correction=-1)
    with pytest.raises(ValueError, match="belief_correction"):
        NBPOptions(belief_correction=2.5)
    assert NBPOptions().belief_correction == 0


def test_loo_kernel_scale_follows_the_data():
    rng = np.random.default_rng(2)
    kernel = 0.3**2 * np.eye(2)
    narrow = 0.02 * rng.standard_normal((2000, 2))  # far narrower than the kernel: smallest scale
    w = np.full(2000, 1 / 2000)
    assert loo_kernel_scale(narrow, w, kernel, rng) == min(KERNEL_SCALES)
    wide = rng.standard_normal((300, 2))  # a kernel near the rule-of-thumb one: largest scale
    assert loo_kernel_scale(wide, np.full(300, 1 / 300), kernel, rng) == max(KERNEL_SCALES)
    middle = 0.3 * rng.standard_normal((3000, 2))  # Silverman's h ~ 0.27 of 0.3: s ~ 0.3
    s = loo_kernel_scale(middle, np.full(3000, 1 / 3000), kernel, rng)
    assert 0.2 < s < 0.5, s
