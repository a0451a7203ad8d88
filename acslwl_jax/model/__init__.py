"""The model layer: the DDN, its inference, the surprise statistics, EM, the environment.

Importing it registers the straight-line CPU lowering of JAX's Threefry hash
(:mod:`acslwl_jax.model.threefry`: the same bits, a faster rollout).
"""

from acslwl_jax.model import threefry as _threefry  # noqa: F401  (registers the lowering)
