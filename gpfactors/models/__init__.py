"""gpfactors.models."""
