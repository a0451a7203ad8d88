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

# The public API, imported on first use (PEP 562), so that ``import acslwl_jax`` (and every submodule
# import, which runs this file first) stays cheap: no pandas, SciPy or JAX until a name is used.
_API = {"run": "acslwl_jax.api", "RunResult": "acslwl_jax.api", "load_run": "acslwl_jax.api",
        "load_sweep": "acslwl_jax.api", "aggregate_sweep": "acslwl_jax.api", "write_aggregate": "acslwl_jax.api",
        "compare": "acslwl_jax.api", "compare_sweep": "acslwl_jax.api", "format_comparison": "acslwl_jax.api",
        # an established latent-variable discovery method (FCI, LPCMCI) beside ACSLWL on the same seeds
        "compare_discovery": "acslwl_jax.api", "Discovery": "acslwl_jax.api",
        "load_config": "acslwl_jax.config", "Config": "acslwl_jax.config", "ConfigError": "acslwl_jax.config",
        "load_study": "acslwl_jax.study",
        # what load_run / RunResult.save (a run directory) and load_sweep / aggregate_sweep raise
        "RunError": "acslwl_jax.api", "AggregateError": "acslwl_jax.api"}
# Modules that are part of the public API: ``acslwl_jax.claims`` scores the paper's claims (SPEC §7),
# ``acslwl_jax.recovery`` a model-world run's recovery of the known truth.
_MODULES = {"claims": "acslwl_jax.output.claims", "recovery": "acslwl_jax.output.recovery"}

__all__ = sorted(_API) + sorted(_MODULES)


def __getattr__(name: str):
    if name in _API:
        import importlib

        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value
        return value
    if name in _MODULES:
        import importlib

        module = importlib.import_module(_MODULES[name])
        globals()[name] = module
        return module
    raise AttributeError(f"module 'acslwl_jax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_API) | set(_MODULES))
