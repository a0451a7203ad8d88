"""ACSLWL-JAX: a batch experiment engine for active causal structure learning with latent variables.

Importing the package before JAX creates its CPU backend pins XLA's CPU code generation to the AVX
instruction set (no fused multiply-add), unless ``ACSLWL_DETERMINISTIC=0`` or ``XLA_FLAGS`` already
sets ``--xla_cpu_max_isa``. With FMA contraction, XLA's vectorised loops round an element
differently depending on its position in the batch, so a seed's numbers would depend on the chunk
size; without it every seed gives the same bits in any batch (see docs/model-choices.md,
"Determinism"). GPU backends are unaffected.
"""

import os as _os

__version__ = "0.1.0"


def _pin_cpu_isa() -> None:
    if _os.environ.get("ACSLWL_DETERMINISTIC", "1") == "0":
        return
    flags = _os.environ.get("XLA_FLAGS", "")
    if "--xla_cpu_max_isa" not in flags:
        _os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_max_isa=AVX").strip()


_pin_cpu_isa()

# The public API (after the pin: nothing below imports JAX at import time).
from acslwl_jax.api import RunResult, aggregate_sweep, load_run, load_sweep, run  # noqa: E402
from acslwl_jax.config import Config, ConfigError, load_config  # noqa: E402

# TODO(#11, after rebasing on the claims helper's merge): `from acslwl_jax.output import claims`
# and add "claims" to __all__ (acslwl_jax/output/claims.py does not exist on main yet).

__all__ = ["Config", "ConfigError", "RunResult", "aggregate_sweep", "load_config", "load_run", "load_sweep",
           "run"]
