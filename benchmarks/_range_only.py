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


def mode_moments(p: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> dict:
    """Per mode (half plane ``"upper"`` / ``"lower"`` of the beacons' line): the mean
    ``[x, y]`` and the standard deviations ``[small, large]`` (square roots of the
    covariance's eigenvalues) of the cell probabilities ``p``, as lists."""
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    out = {"mean": {}, "sd": {}}
    for side, mask in (("upper", pts[:, 1] > 0), ("lower", pts[:, 1] <= 0)):
        w = p.ravel() * mask
        w = w / w.sum()
        mu = w @ pts
        c = (pts - mu).T @ ((pts - mu) * w[:, None])
        out["mean"][side] = [float(v) for v in mu]
        out["sd"][side] = [float(v) for v in np.sqrt(np.linalg.eigvalsh(c))]
    return out


def kl_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """``KL(p || q) = sum p log(p / q)`` over grid cells (q floored at 1e-300)."""
    m = p > 0
    return float(np.sum(p[m] * (np.log(p[m]) - np.log(np.maximum(q[m], 1e-300)))))


def run_range_only(quick: bool = False, *, n_particles: int | None = None, seed: int = 0, grid: int | None = None,
                   options: NBPOptions | None = None, arrays: bool = False) -> dict:
    """NBP on the synthetic problem against the grid reference: a dict of figures
    (``mass_upper``/``mass_lower`` of belief and reference, ``mass_error`` (the larger
    difference), ``kl`` (nats), ``seconds``); with ``arrays``, also ``xs``, ``ys``,
    ``reference``, ``belief_grid`` and the ``belief`` itself, for plots. ``mode_mean`` /
    ``mode_sd`` (and ``reference_mode_mean`` / ``reference_mode_sd``): each mode's mean and
    standard deviations on the grid (``mode_moments``).

    Defaults: 1000 particles on a 201 x 201 grid (``quick``: 300 on 121 x 121), sampled
    ring messages with kernel bandwidth 0.05, and beliefs importance-corrected through
    the ring messages with 256 beacon draws each
    (``NBPOptions(bandwidth=0.05, belief_correction=256)``).
    """
    n_particles = n_particles or (300 if quick else 1000)
    grid = grid or (121 if quick else 201)
    options = options or NBPOptions(bandwidth=0.05, belief_correction=256)
    graph, initial, _truth = range_only_problem()
    xs, ys, ref = reference_grid(n=grid)
    opts = (options or NBPOptions()).replace(n_particles=n_particles)
    t0 = time.perf_counter()
    beliefs = nbp(graph, initial, options=opts, seed=seed)
    seconds = time.perf_counter() - t0
    q = belief_on_grid(beliefs[P(0)], xs, ys)
    ru, rl = mode_masses(ref, ys)
    bu, bl = mode_masses(q, ys)
    out = {"n_particles": n_particles, "grid": grid, "seed": seed, "schedule": beliefs.diagnostics.schedule,
           "bandwidth": opts.bandwidth, "reference_mass_upper": ru, "reference_mass_lower": rl, "mass_upper": bu,
           "mass_lower": bl, "mass_error": max(abs(bu - ru), abs(bl - rl)), "kl": kl_divergence(ref, q),
           "belief_correction": opts.belief_correction, "seconds": seconds}
    for name, grid_p in (("", q), ("reference_", ref)):
        moments = mode_moments(grid_p, xs, ys)
        out[f"{name}mode_mean"], out[f"{name}mode_sd"] = moments["mean"], moments["sd"]
    if arrays:
        out.update(xs=xs, ys=ys, reference=ref, belief_grid=q, belief=beliefs[P(0)])
    return out


# ---- Plaza2 ----------------------------------------------------------------------------------
#: gtsam's RangeISAMExample_plaza2 noise: prior on the first pose, odometry per step, ranges
#: (sigma 100 under a Tukey(15) robust kernel)
PLAZA_PRIOR_SIGMAS = (1.0, 1.0, np.pi)
PLAZA_ODOMETRY_SIGMAS = (0.05, 0.01, 0.2)
PLAZA_RANGE_SIGMA, PLAZA_TUKEY = 100.0, 15.0
#: the example's beacon start when it does not use the true beacons (drawn near the origin)
PLAZA_NAIVE_BEACONS = {1: (3.5784, 2.76944), 6: (-1.34989, 3.03492), 0: (0.725404, -0.0630549),
                       5: (0.714743, -0.204966)}


def plaza_graph(data, n_steps: int | None = None):
    """The example's factor graph over the first ``n_steps`` odometry steps (default all):
    ``(graph, poses)``, poses ``X(i)`` (dead-reckoning start) and beacons ``L(id)``."""
    from gtsam.symbol_shorthand import L, X

    poses = data.dead_reckoning(n_steps)
    m = len(poses) - 1
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(X(0), data.start, gtsam.noiseModel.Diagonal.Sigmas(np.array(PLAZA_PRIOR_SIGMAS))))
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array(PLAZA_ODOMETRY_SIGMAS))
    for i, step in enumerate(data.steps()[:m]):
        graph.add(gtsam.BetweenFactorPose2(X(i), X(i + 1), step, odo))
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Tukey.Create(PLAZA_TUKEY),
                                           gtsam.noiseModel.Isotropic.Sigma(1, PLAZA_RANGE_SIGMA))
    for (_t, b, r), i in zip(data.ranges, data.range_pose_index()):
        if i <= m:
            graph.add(gtsam.RangeFactor2D(X(int(i)), L(int(b)), float(r), noise))
    return graph, poses


def plaza_errors(data, values, n_poses: int) -> dict:
    """Beacon errors against TL (m, per id) and the path RMS (positions against GT, m)."""
    from gtsam.symbol_shorthand import L, X

    beacons = {int(b): float(np.linalg.norm(values.atVector(L(b)) - xy)) for b, xy in data.beacons.items()
               if values.exists(L(b))}
    xy = np.array([values.atPose2(X(i)).translation() for i in range(n_poses)])
    rms = float(np.sqrt(np.mean(np.sum((xy - data.ground_truth[:n_poses, 1:3]) ** 2, 1))))
    return {"beacon_error": beacons, "path_rms": rms}


def _values(poses, beacons) -> gtsam.Values:
    from gtsam.symbol_shorthand import L, X

    v = gtsam.Values()
    for i, p in enumerate(poses):
        v.insert(X(i), p)
    for b, xy in beacons.items():
        v.insert(L(int(b)), np.asarray(xy, dtype=np.float64))
    return v


def _lm(graph, initial, max_iterations: int = 100) -> gtsam.Values:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()


def plaza_beacon_beliefs(data, n_ranges: int = 150, range_sigma: float = 1.0, pose_sigma: float = 1.0,
                         n_particles: int = 300, seed: int = 0, options: NBPOptions | None = None):
    """NBP over the four beacons and the poses of the first ``n_ranges`` ranges.

    Each pose the ranges are taken at is a ``Pose2`` key with a ``PriorFactorPose2`` at
    dead reckoning (``pose_sigma`` m in position, 0.1 rad in heading: the drift over
    that stretch); each range a ``RangeFactor2D`` (Gaussian, ``range_sigma``). A beacon
    starts from nothing: its belief is the product of the rings its ranges send it
    (``FactorView`` samples a range factor's message to a point on the ring around the
    pose's draws). Returns ``Beliefs`` (beacons ``L(id)``, poses ``X(i)``) and the
    ranges used.
    """
    from gtsam.symbol_shorthand import L, X

    idx = data.range_pose_index()[:n_ranges]
    poses = data.dead_reckoning(int(idx.max()))
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(1, range_sigma)
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([pose_sigma, pose_sigma, 0.1]))
    for (_t, b, r), i in zip(data.ranges[:n_ranges], idx):
        i, b = int(i), int(b)
        if not initial.exists(X(i)):
            initial.insert(X(i), poses[i])
            graph.add(gtsam.PriorFactorPose2(X(i), poses[i], prior))
        graph.add(gtsam.RangeFactor2D(X(i), L(b), float(r), noise))
        if not initial.exists(L(b)):
            initial.insert(L(b), np.zeros(2))
    opts = (options or NBPOptions(iterations=1, schedule="forward-backward")).replace(n_particles=n_particles)
    return nbp(graph, initial, options=opts, seed=seed), data.ranges[:n_ranges]


def run_plaza(quick: bool = False, *, n_steps: int | None = None, n_ranges: int | None = None, n_particles: int | None = None,
              seed: int = 0, lm_baselines: bool = True) -> dict:
    """Plaza2 range-only SLAM over the first ``n_steps`` odometry steps (default all;
    ``quick``: 1500), ``n_particles`` per message (default 200; ``quick``: 100), the beacons
    from the first ``n_ranges`` ranges (default 300; ``quick``: 150).

    - ``lm_naive``: gtsam LM on the example's graph from dead reckoning and the example's
      naive beacons (near the origin); ``lm_truth``: from the true beacons (the best case);
    - ``nbp``: the beacons from NBP alone (``plaza_beacon_beliefs``: rings of the first
      ``n_ranges`` ranges, each beacon at its belief's mode), then the Laplace
      treatment of the whole graph -- poses and beacons Gaussian, gtsam LM from dead
      reckoning and the NBP beacons.

    Returns a dict of ``{"beacon_error": {id: m}, "path_rms": m, "seconds": s}`` per method
    and ``nbp_beacons`` (the NBP beacon estimates, before the Laplace pass).
    """
    from gtsam.symbol_shorthand import L

    from gpfactors.datasets import plaza

    if n_steps is None and quick:
        n_steps = 1500
    n_particles = n_particles or (100 if quick else 200)
    n_ranges = n_ranges or (150 if quick else 300)
    data = plaza("Plaza2")
    graph, poses = plaza_graph(data, n_steps)
    out = {"n_poses": len(poses), "n_factors": int(graph.size()), "n_ranges": n_ranges, "n_particles": n_particles}
    if lm_baselines:
        for name, start in (("lm_naive", PLAZA_NAIVE_BEACONS), ("lm_truth", data.beacons)):
            t0 = time.perf_counter()
            res = _lm(graph, _values(poses, start))
            out[name] = {**plaza_errors(data, res, len(poses)), "seconds": time.perf_counter() - t0}
    t0 = time.perf_counter()
    beliefs, _used = plaza_beacon_beliefs(data, n_ranges, n_particles=n_particles, seed=seed)
    t_nbp = time.perf_counter() - t0
    start = {b: beliefs[L(b)].mode() for b in data.beacons if L(b) in beliefs}
    out["nbp_beacons"] = {b: [float(v) for v in xy] for b, xy in start.items()}
    out["nbp_beacon_error"] = {b: float(np.linalg.norm(xy - data.beacons[b])) for b, xy in start.items()}
    res = _lm(graph, _values(poses, start))
    out["nbp"] = {**plaza_errors(data, res, len(poses)), "seconds": time.perf_counter() - t0, "nbp_seconds": t_nbp}
    return out
