"""Diff-GNO server aggregation: the VE-SDE, its score model and the spectral-latent sampler."""
