"""gpfactors.inference."""
