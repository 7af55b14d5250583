"""gpfactors.sim."""
