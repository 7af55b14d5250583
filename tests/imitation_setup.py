"""The tiny imitation setting the control tests share: ``TINY`` (3 bootstrap + 1
constrained trial, 8 GP iterations, 20 NBP particles; every constrained trial inferred,
``keep_balanced=False``, since the tiny squat's bootstrap trials balance) and
``squat_demos()`` (3 repetitions of a 24-step squat, seed 0)."""

from __future__ import annotations

import functools

from gpfactors.models.imitation.config import (ForwardModelSettings, ImitationConfig, LoopSettings, NBPSettings,
                                               TrialSettings)

TINY = ImitationConfig(stride=3, trials=TrialSettings(bootstrap=3, constrained=1, workers=0),
                       forward_model=ForwardModelSettings(gp_iterations=8), nbp=NBPSettings(particles=20),
                       loop=LoopSettings(keep_balanced=False))


@functools.lru_cache(maxsize=1)
def squat_demos():
    """The demonstration repetitions (a tuple of arrays, cached per process)."""
    from gpfactors.sim.demonstrations import make_demonstration

    return tuple(make_demonstration("squat", seed=0, length=24, n_repetitions=3).repetitions)
