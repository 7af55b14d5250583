"""`gpfactors demo`: a small GP-factor demo (until the cloth pipeline takes over this verb).

A damped pendulum is simulated; a GP learns its one-step change from random transitions;
the GP becomes GPDynamicsFactors of a gtsam graph together with noisy angle
measurements; ``gpfactors.inference.optimize`` recovers the full state trajectory
(angle *and* the unmeasured angular velocity) and ``gtsam.Marginals`` its uncertainty.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

HELP = "small GP-factor demo: learn pendulum dynamics, MAP-smooth a noisy trajectory in gtsam"

DT, DAMPING, GRAVITY = 0.05, 0.3, 9.81


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=200, help="trajectory length T (default: %(default)s)")
    parser.add_argument("--train", type=int, default=80, help="GP training transitions (default: %(default)s)")
    parser.add_argument("--noise", type=float, default=0.1, help="angle measurement noise, rad (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures as JSON to this path")


def pendulum_step(x: np.ndarray) -> np.ndarray:
    """One semi-implicit Euler step of a damped pendulum; ``x: (..., 2)`` = (angle, velocity)."""
    theta, omega = x[..., 0], x[..., 1]
    omega = omega + DT * (-GRAVITY * np.sin(theta) - DAMPING * omega)
    return np.stack([theta + DT * omega, omega], axis=-1)


def run(args: argparse.Namespace) -> int:
    import gtsam
    from gtsam.symbol_shorthand import X

    from gpfactors.factors import GPDynamicsFactor, LinearGaussianFactor
    from gpfactors.inference import optimize
    from gpfactors.models.gp import GPRegression
    from gpfactors.models.kernels import RBFKernel

    if args.steps < 2 or args.train < 5 or not args.noise > 0:
        raise SystemExit("gpfactors demo: need --steps >= 2, --train >= 5 and --noise > 0")
    start = time.perf_counter()
    rng = np.random.default_rng(args.seed)

    # 1. data: random transitions of the true system (inputs x_t, targets x_{t+1} - x_t)
    inputs = rng.uniform([-2.5, -5.0], [2.5, 5.0], size=(args.train, 2))
    targets = pendulum_step(inputs) - inputs + 1e-3 * rng.normal(size=inputs.shape)
    gp = GPRegression(inputs, targets, RBFKernel(2, lengthscale=[1.0, 2.0]), noise_var=1e-4)
    gp.fit(method="lbfgs", max_iter=100)
    predictor = gp.predictor()
    print(f"[1/3] GP trained on {args.train} transitions (noise var {float(gp.noise_var.detach()):.2e})")

    # 2. a trajectory of the true system, angle measured with noise
    truth = np.zeros((args.steps, 2))
    truth[0] = [2.0, 0.0]
    for t in range(1, args.steps):
        truth[t] = pendulum_step(truth[t - 1])
    measured = truth[:, 0] + args.noise * rng.normal(size=args.steps)

    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(args.steps):
        graph.add(LinearGaussianFactor(X(t), np.array([[1.0, 0.0]]), [args.noise**2], measured=[measured[t]]))
        initial.insert(X(t), np.array([measured[t], 0.0]))  # velocity unknown: start at 0
        if t > 0:
            graph.add(GPDynamicsFactor(predictor, X(t), [X(t - 1)], base=X(t - 1)))
    print(f"[2/3] graph: {graph.size()} factors over {args.steps} states")

    # 3. MAP and marginals
    result, info = optimize(graph, initial, return_info=True)
    estimate = np.array([result.atVector(X(t)) for t in range(args.steps)])
    marginals = gtsam.Marginals(graph, result)
    sd = np.array([np.sqrt(np.diag(marginals.marginalCovariance(X(t)))) for t in range(args.steps)])
    figures = {
        "steps": args.steps,
        "lm_iterations": info.iterations,
        "initial_error": info.errors[0],
        "final_error": info.errors[-1],
        "angle_rmse_measured": float(np.sqrt(np.mean((measured - truth[:, 0]) ** 2))),
        "angle_rmse_map": float(np.sqrt(np.mean((estimate[:, 0] - truth[:, 0]) ** 2))),
        "velocity_rmse_map": float(np.sqrt(np.mean((estimate[:, 1] - truth[:, 1]) ** 2))),
        "velocity_rms": float(np.sqrt(np.mean(truth[:, 1] ** 2))),
        "mean_marginal_sd": sd.mean(axis=0).tolist(),
        "seconds": time.perf_counter() - start,
    }
    print(f"[3/3] MAP in {info.iterations} LM iterations ({info.reason}); error {info.errors[0]:.3g} -> "
          f"{info.errors[-1]:.3g}")
    print(f"  angle RMSE: measurements {figures['angle_rmse_measured']:.4f} rad, MAP {figures['angle_rmse_map']:.4f} rad")
    print(f"  velocity (never measured) RMSE: MAP {figures['velocity_rmse_map']:.4f} rad/s "
          f"(velocity RMS {figures['velocity_rms']:.3f})")
    print(f"  mean marginal sd (angle, velocity): {sd.mean(axis=0).round(4).tolist()}")
    print(f"  done in {figures['seconds']:.1f} s")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0
