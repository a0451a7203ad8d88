"""ACSLWL-JAX: a batch experiment engine for active causal structure learning with latent variables."""

__version__ = "0.1.0"
