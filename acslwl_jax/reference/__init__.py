"""Plain NumPy references of the model, independent of the JAX code (no JAX import): the oracle of
the tests and the baseline of the benchmarks (:mod:`acslwl_jax.reference.numpy_reference`)."""
