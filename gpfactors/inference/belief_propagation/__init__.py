"""Nonparametric belief propagation (NBP) over any ``gtsam.NonlinearFactorGraph``.

Sudderth, Ihler, Freeman & Willsky (2003/2010) on a factor graph, as the imitation
paper uses it (Sec. V, Eqs. 10-14): messages and beliefs are weighted Gaussian mixtures
(``GaussianMixture``) over single variables.

- A variable's belief, and its message to a factor, is the product of its incoming
  factor messages (all but the recipient's), drawn with ``products.product`` (exact for
  two messages, multiscale/Gibbs sampling for more), times its evidence -- unary
  factors and observed keys -- applied by ``evidence.apply_evidence`` (Eq. 10, 11, 14).
- A factor's message to a variable is a Monte-Carlo integral over its other variables
  drawn from their messages (Eq. 12, 13): the factor ``sample`` s the target where it is
  a conditional density of it (a GP forward model samples its predictive
  distribution), otherwise the target comes from the factor's per-draw linearization
  with importance weights (``messages.factor_message``).

Schedules (``NBPOptions.schedule``):

``"forward-backward"``
    On a tree (a chain, an HMM) the two-pass schedule rooted at the last key of
    ``ordering`` (default time-major, so ``X(0..T)`` runs forward in time, then
    backward): one iteration is exact BP. On a loopy graph
    (a DBN), forward and backward sweeps over ``ordering``: a factor's message to a
    variable is updated in the forward sweep when some other key of the factor comes
    earlier, in the backward sweep when some comes later.
``"synchronous"``
    Every message recomputed from the previous iteration's messages (flooding).
``"residual"``
    Each iteration updates, in order of decreasing residual, the half of the messages
    whose inputs changed most (a message's residual is the Hellinger distance between
    its successive moment-matched Gaussians, passed on to the messages it feeds).
``"bayes_tree"``
    One upward and one downward pass over the cliques of the graph's Bayes tree (GTSAM's
    symbolic elimination, COLAMD or ``ordering``), the mm-iSAM design: exact Gaussian
    algebra in cliques of linear-Gaussian factors (beliefs equal ``gtsam.Marginals``),
    importance sampling over the clique's variables elsewhere, or every clique Gaussian
    at the MAP estimate with ``NBPOptions(clique_mode="laplace")``. Exact on loopy
    Gaussian graphs, where the loopy schedules under-estimate variances (module
    ``bayes_tree``; ``nbp`` only, not ``nbp_step``).
``"auto"``
    ``"bayes_tree"`` on a graph with loops whose particle cliques have at most
    ``NBPOptions.clique_dim_limit`` dimensions, else ``"forward-backward"``
    (``beliefs.diagnostics.schedule`` says which ran; ``NBPProblem`` resolves it to
    ``"forward-backward"``).

``damping`` in [0, 1) mixes each new message with the old one (``(1 - damping) new +
damping old``, re-estimated as a kernel density estimate of n draws).

Shape of the API (the Gibbs sampler's init/step, with the structure built once)::

    options = NBPOptions(n_particles=500, iterations=10)        # settings, validated once
    problem = NBPProblem(graph, initial, options, evidence=..., ordering=...)  # structure
    state = nbp_init(problem)                                   # NBPState (immutable)
    state, info = nbp_step(problem, state, rng)                 # new state, StepInfo
    beliefs = nbp_beliefs(problem, state)                       # Beliefs

``nbp_run(problem, rng)`` is that loop until ``options.iterations`` or convergence, and
``nbp(graph, initial, n_particles=..., iterations=..., seed=...)`` builds the problem and
runs it.

Modules: ``options`` (``NBPOptions``), ``problem`` (``NBPProblem``), ``step``
(``NBPState``, ``nbp_init``, ``nbp_step``), ``driver`` (``nbp``, ``nbp_run``), ``results``
(``Beliefs``, ``NBPDiagnostics``); the messages themselves in ``factor_view``,
``gauss_newton``, ``messages`` and ``evidence``; the beliefs' importance correction
through range factors' ring messages in ``ring_correction``
(``NBPOptions.belief_correction``); the Bayes-tree schedule in
``bayes_tree`` (``BayesTreeProblem``), ``bayes_tree_structure`` (cliques),
``bayes_tree_gaussian`` (exact cliques), ``bayes_tree_particles`` (sampled cliques) and
``bayes_tree_values`` (key spaces and beliefs).
"""

from gpfactors.inference.belief_propagation.bayes_tree import BayesTreeProblem, CliqueInfo
from gpfactors.inference.belief_propagation.driver import nbp, nbp_beliefs, nbp_run, state_beliefs
from gpfactors.inference.belief_propagation.messages import MESSAGE_MODES
from gpfactors.inference.belief_propagation.options import SCHEDULES, NBPOptions
from gpfactors.inference.belief_propagation.problem import NBPProblem
from gpfactors.inference.belief_propagation.results import Beliefs, NBPDiagnostics, gaussian_hellinger
from gpfactors.inference.belief_propagation.step import NBPState, StepInfo, nbp_init, nbp_step

__all__ = ["MESSAGE_MODES", "SCHEDULES", "BayesTreeProblem", "Beliefs", "CliqueInfo", "NBPDiagnostics", "NBPOptions", "NBPProblem", "NBPState",
           "StepInfo", "gaussian_hellinger", "nbp", "nbp_beliefs", "nbp_init", "nbp_run", "nbp_step",
           "state_beliefs"]
