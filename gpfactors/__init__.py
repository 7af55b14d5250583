"""gpfactors: nonparametric probabilistic models as GTSAM factors.

Subpackages (dependencies point one way, see DESIGN.md):

- ``gpfactors.sim``       PyBullet cloth and humanoid worlds, dataset I/O (needs nothing else)
- ``gpfactors.factors``   GTSAM custom factors with a batched fast path (gtsam/numpy only)
- ``gpfactors.inference`` MAP (``optimize``), NBP (``nbp``) and Gibbs over factor graphs
- ``gpfactors.models``    Gaussian processes, CGPDM, MoCGPDM, the imitation DBN
"""

__version__ = "0.1.0"
