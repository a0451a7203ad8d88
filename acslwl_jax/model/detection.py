"""Latent-variable detection and the XM hidden-variable structure (SPEC §4, paper §5.1).

* A step is a **latent event** when the utility surprise is negative and the probability of
  influence is high: ``C_U < 0`` and ``IP_HV >= threshold`` (default ``1 - alpha/2``, i.e.
  ``|C_U| >= z_{1-alpha/2}``). The rollout already marks them (``Trace.latent``).
* The **related variables** are the observation variables whose surprise test rejects H0 at the
  epoch's latent events: ``per_step`` mode counts per-step rejections (eq:hypothesis test) and
  needs at least ``min_rejections``; ``pooled`` mode uses the Lindeberg statistic
  ``Z_X = sum_i s_i / sqrt(n)`` over the n latent events and rejects when ``|Z_X| >= z_{1-alpha/2}``.
* The **XM topology** (§5.1.4): a binary HV_t whose parents are the related variables at t and
  whose children are the same variables at t+1. It is a pair of boolean masks (data, not code).

All functions act on one seed's trace and are vmappable over seeds.
"""

from __future__ import annotations

import jax.numpy as jnp

from acslwl_jax.model import surprise
from acslwl_jax.types import Array


def latent_events(c_u: Array, ip_hv: Array, active: Array, threshold) -> Array:
    """Latent events of an epoch: ``C_U < 0`` and ``IP_HV >= threshold`` at active steps.

    Args:
      c_u: float[T] utility surprise coefficients; ip_hv: float[T]; active: bool[T].
      threshold: float scalar.

    Returns:
      bool[T].
    """
    return (c_u < 0) & (ip_hv >= threshold) & active


def rejection_counts(reject: Array, events: Array) -> Array:
    """Number of latent events at which each variable's per-step test rejects. int32[4]."""
    return jnp.sum(reject & events[:, None], axis=0).astype(jnp.int32)


def pooled_statistics(s: Array, events: Array) -> Array:
    """Pooled statistic ``Z_X = sum_{latent} s_i / sqrt(n)`` of each variable. float[4].

    Args:
      s: float[T, 4] signed standardised information; events: bool[T].
    """
    return surprise.pooled_statistic(s.T, events[None, :])


def related_variables(reject: Array, s: Array, events: Array, alpha, *, test: str = "per_step",
                      min_rejections: int = 1, pooled_critical=None) -> Array:
    """Observation variables related to the latent variable in this epoch (SPEC §4).

    Args:
      reject: bool[T, 4] per-step test rejections; s: float[T, 4]; events: bool[T] latent events.
      alpha: test level (pooled mode); test: ``per_step`` | ``pooled`` (static);
      min_rejections: per-step mode threshold (static or traced int).
      pooled_critical: optional float[4] critical values of ``|Z_X|`` (calibrated); default
        ``z_{1-alpha/2}`` for every variable.

    Returns:
      bool[4] over (D, HA, BT, TVF); all False when the epoch has no latent event.
    """
    if test == "per_step":
        related = rejection_counts(reject, events) >= min_rejections
    elif test == "pooled":
        z = pooled_statistics(s, events)
        crit = surprise.z_critical(alpha) if pooled_critical is None else pooled_critical
        related = jnp.abs(z) >= crit
    else:
        raise ValueError(f"surprise.test must be per_step or pooled, got {test!r}")
    return related & jnp.any(events)


def xm_structure(related: Array) -> tuple[Array, Array]:
    """XM topology: parents = children = the related variables. Returns (bool[4], bool[4])."""
    return related, related
