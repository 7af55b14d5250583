"""Models: Gaussian processes, CGPDM, MoCGPDM, the imitation DBN.

Import from the submodules (``gpfactors.models.gp``, ``gpfactors.models.cgpdm``, ...);
this package does not import them eagerly, so importing one model stays cheap.
"""
