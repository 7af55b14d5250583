"""Algorithms over any ``gtsam.NonlinearFactorGraph``: MAP, NBP, Gibbs.

Never imports ``gpfactors.models``: the bridge is the factor graph.
"""

# each part adds its own import line(s) and __all__ entries below its marker
__all__: list[str] = []
# -- optimize (foundation) --
from gpfactors.inference.levenberg_marquardt import OptimizeInfo, optimize
__all__ += ["OptimizeInfo", "optimize"]
# -- nbp --
# -- gibbs --
from gpfactors.inference.gibbs import (AssignmentFactor, DirichletProcessPrior, GibbsSampler, GibbsState,
                                       SweepInfo, run_gibbs)
__all__ += ["AssignmentFactor", "DirichletProcessPrior", "GibbsSampler", "GibbsState", "SweepInfo", "run_gibbs"]

