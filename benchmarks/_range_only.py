"""Range-only problems for NBP: a synthetic two-beacon problem with mirrored modes, and Plaza2.

``run_range_only(...)``: a 2-D point ``P`` observed by one range from each of two
beacons ``B1``, ``B2`` (2-D points with tight priors), plus a weak prior on ``P``: the
posterior of ``P`` has two modes mirrored across the beacons' line, of unequal mass
(the prior's centre is off the line). The reference posterior is computed on a fine
grid over ``P``, the beacons integrated out by Gauss-Hermite quadrature. NBP's belief
of ``P`` (its own mixture density, evaluated on the same grid and renormalised there)
is compared with it: each mode's mass (the half plane on each side of the line) and
``KL(reference || belief)`` in nats.

``run_plaza(...)``: range-only SLAM on CMU's Plaza2 (``gpfactors.datasets.plaza``):
gtsam's Levenberg-Marquardt from a naive beacon start and from the true beacons (the
best case), and NBP from nothing but the measurements.

Both return dicts of figures; ``benchmarks/nbp_loopy.py`` prints them.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, P

from gpfactors.inference import nbp
from gpfactors.inference.belief_propagation import NBPOptions

BEACONS = np.array([[-1.5, 0.0], [1.5, 0.0]])
TRUE_POINT = np.array([0.5, 1.2])


def range_only_problem(range_sigma: float = 0.1, beacon_sigma: float = 0.05, prior_mean=(0.3, 0.4),
                       prior_sigma: float = 2.0):
    """The synthetic problem: ``(graph, initial, truth)`` with keys ``P(0)``, ``B(1)``, ``B(2)``.

    Ranges are the exact distances from ``TRUE_POINT`` (no noise drawn, so the two modes
    sit at ``(0.5, +-1.2)``); ``initial`` puts P on the beacons' line (between the modes).
    """
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    graph.add(gtsam.PriorFactorVector(P(0), np.asarray(prior_mean, float),
                                      gtsam.noiseModel.Isotropic.Sigma(2, prior_sigma)))
    initial.insert(P(0), np.array([0.0, 0.0]))
    for j, b in enumerate(BEACONS, start=1):
        graph.add(gtsam.PriorFactorVector(B(j), b, gtsam.noiseModel.Isotropic.Sigma(2, beacon_sigma)))
        graph.add(gtsam.RangeFactor2(P(0), B(j), float(np.linalg.norm(TRUE_POINT - b)),
                                     gtsam.noiseModel.Isotropic.Sigma(1, range_sigma)))
        initial.insert(B(j), b.copy())
    return graph, initial, TRUE_POINT


def reference_grid(range_sigma: float = 0.1, beacon_sigma: float = 0.05, prior_mean=(0.3, 0.4),
                   prior_sigma: float = 2.0, n: int = 401, half_width: float = 3.0, quad: int = 12):
    """The reference posterior of P on an ``n x n`` grid over ``[-w, w]^2``: ``(xs, ys, p)``
    with ``p: (n, n)`` cell probabilities (``p[i, j]`` at ``(xs[j], ys[i])``, sum 1).

    Each range likelihood ``int N(r; |P - b|, s_r^2) N(b; b_j, s_b^2 I) db`` is integrated
    over the beacon by ``quad x quad`` Gauss-Hermite nodes; the prior is evaluated exactly.
    """
    xs = np.linspace(-half_width, half_width, n)
    ys = np.linspace(-half_width, half_width, n)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    logp = -0.5 * np.sum((pts - np.asarray(prior_mean)) ** 2, 1) / prior_sigma**2
    nodes, wts = np.polynomial.hermite_e.hermegauss(quad)  # probabilists': weight exp(-x^2/2)
    wts = wts / wts.sum()
    for b in BEACONS:
        r = float(np.linalg.norm(TRUE_POINT - b))
        like = np.zeros(len(pts))
        for a, wa in zip(nodes, wts):
            for c, wc in zip(nodes, wts):
                bb = b + beacon_sigma * np.array([a, c])
                dist = np.linalg.norm(pts - bb, axis=1)
                like += wa * wc * np.exp(-0.5 * ((dist - r) / range_sigma) ** 2)
        logp += np.log(np.maximum(like, 1e-300))
    p = np.exp(logp - logp.max())
    p /= p.sum()
    return xs, ys, p.reshape(n, n)


def belief_on_grid(belief, xs, ys) -> np.ndarray:
    """A belief mixture's density on the grid, renormalised to cell probabilities ``(n, n)``."""
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    lq = belief.logpdf(pts)
    q = np.exp(lq - lq.max())
    return (q / q.sum()).reshape(len(ys), len(xs))


def mode_masses(p: np.ndarray, ys: np.ndarray) -> tuple[float, float]:
    """Mass above and below the beacons' line (y = 0), the two modes' masses."""
    upper = float(p[ys > 0].sum())
    return upper, 1.0 - upper


def kl_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """``KL(p || q) = sum p log(p / q)`` over grid cells (q floored at 1e-300)."""
    m = p > 0
    return float(np.sum(p[m] * (np.log(p[m]) - np.log(np.maximum(q[m], 1e-300)))))


def run_range_only(n_particles: int = 500, seed: int = 0, grid: int = 401, options: NBPOptions | None = None,
                   schedule: str | None = None) -> dict:
    """NBP on the synthetic problem against the grid reference: a dict of figures
    (``mass_upper``/``mass_lower`` of belief and reference, ``mass_error`` (the larger
    difference), ``kl`` (nats), ``seconds``), and the arrays ``xs``, ``ys``, ``reference``,
    ``belief_grid`` and the ``belief`` itself for plots."""
    graph, initial, _truth = range_only_problem()
    xs, ys, ref = reference_grid(n=grid)
    opts = (options or NBPOptions()).replace(n_particles=n_particles)
    if schedule is not None:
        opts = opts.replace(schedule=schedule)
    t0 = time.perf_counter()
    beliefs = nbp(graph, initial, options=opts, seed=seed)
    seconds = time.perf_counter() - t0
    q = belief_on_grid(beliefs[P(0)], xs, ys)
    ru, rl = mode_masses(ref, ys)
    bu, bl = mode_masses(q, ys)
    return {"n_particles": n_particles, "seed": seed, "schedule": beliefs.diagnostics.schedule,
            "reference_mass_upper": ru, "reference_mass_lower": rl, "mass_upper": bu, "mass_lower": bl,
            "mass_error": max(abs(bu - ru), abs(bl - rl)), "kl": kl_divergence(ref, q), "seconds": seconds,
            "xs": xs, "ys": ys, "reference": ref, "belief_grid": q, "belief": beliefs[P(0)]}
