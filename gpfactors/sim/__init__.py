"""PyBullet worlds (cloth, humanoid) and dataset I/O. Needs nothing from the rest of gpfactors.

Import from the submodules (``gpfactors.sim.cloth``, ``gpfactors.sim.dataset``,
``gpfactors.sim.humanoid``); pybullet is only loaded by the worlds that need it.
"""
