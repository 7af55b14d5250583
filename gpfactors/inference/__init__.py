"""Algorithms over any ``gtsam.NonlinearFactorGraph``: MAP, NBP, Gibbs.

Never imports ``gpfactors.models``: the bridge is the factor graph.
"""

# each part adds its own import line(s) and __all__ entries below its marker
__all__: list[str] = []
# -- optimize (foundation) --
from gpfactors.inference.levenberg_marquardt import OptimizeInfo, optimize
__all__ += ["OptimizeInfo", "optimize"]
# -- nbp --
from gpfactors.inference.belief_propagation import (SCHEDULES, Beliefs, NBPDiagnostics, NBPState, StepInfo, nbp,
                                                    nbp_init, nbp_step)
from gpfactors.inference.mixture import GaussianMixture
from gpfactors.inference.products import DEFAULT_PRODUCT_METHOD, PRODUCT_METHODS, ProductResult, exact_product, product
__all__ += ["Beliefs", "DEFAULT_PRODUCT_METHOD", "GaussianMixture", "NBPDiagnostics", "NBPState", "PRODUCT_METHODS",
            "ProductResult", "SCHEDULES", "StepInfo", "exact_product", "nbp", "nbp_init", "nbp_step", "product"]
# -- gibbs --
from gpfactors.inference.gibbs import (AssignmentFactor, DirichletProcessPrior, GibbsSampler, GibbsState,
                                       SweepInfo, run_gibbs)
__all__ += ["AssignmentFactor", "DirichletProcessPrior", "GibbsSampler", "GibbsState", "SweepInfo", "run_gibbs"]

