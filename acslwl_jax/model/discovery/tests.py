"""Independence tests and the intratemporal graph G_0 (paper §4.1): the G-test ``G = 2 N I(X;Y)``
against chi-square with ``(|X|-1)(|Y|-1)`` degrees of freedom, and the orientation of a dependent pair
by the entropy causal coefficient ``C(X, Y) = H(X)/log|X| - H(Y)/log|Y|`` (paper eq. ``Coef_entropy``).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from acslwl_jax.model.discovery.estimators import entropy_from_counts, entropy_of, joint_counts
from acslwl_jax.vocab import OBS_CARDS

Array = jax.Array

#: The 6 unordered pairs (i < j) of observation variables tested for G_0.
PAIRS = tuple(itertools.combinations(range(4), 2))


def chi2_sf(stat: Array, dof: Array) -> Array:
    """Chi-square upper tail ``P(chi2_dof >= stat) = Q(dof / 2, stat / 2)`` (regularised
    upper incomplete gamma, ``jax.scipy.special.gammaincc``). Elementwise, ``float[...]``."""
    stat = jnp.maximum(jnp.asarray(stat), 0.0)
    return jax.scipy.special.gammaincc(jnp.asarray(dof, stat.dtype) / 2.0, stat / 2.0)


def g_statistic(counts: Array) -> tuple[Array, Array, Array]:
    """``(I, G, dof)`` of the G-test of independence from a 2-D count table (see :func:`g_test`)."""
    n = jnp.sum(counts)
    mi = entropy_from_counts(counts, (0,)) + entropy_from_counts(counts, (1,))
    mi = jnp.maximum(mi - entropy_from_counts(counts), 0.0)
    dof = jnp.asarray((counts.shape[0] - 1) * (counts.shape[1] - 1), mi.dtype)
    return mi, 2.0 * n * mi, dof


def g_test(counts: Array) -> tuple[Array, Array, Array, Array]:
    """G-test of independence of X and Y from their 2-D count table.

    ``G = 2 N I(X; Y)`` (natural log; the likelihood-ratio statistic
    ``2 sum n_xy log(n_xy N / (n_x n_y))``), asymptotically chi-square with
    ``dof = (|X| - 1)(|Y| - 1)`` (nominal cardinalities) under independence;
    ``p = P(chi2_dof >= G) = gammaincc(dof / 2, G / 2)``.

    Args:
      counts: float[|X|, |Y|] joint counts.

    Returns:
      ``(mi, G, dof, p_value)``, float[] each.
    """
    mi, g, dof = g_statistic(counts)
    return mi, g, dof, chi2_sf(g, dof)


# --------------------------------------------------------------------------------------------
# 3. Intratemporal graph G_0
# --------------------------------------------------------------------------------------------


class Intratemporal(NamedTuple):
    """Tests and orientations of the 6 pairs ``PAIRS`` (i < j) of observation variables at t."""

    entropy: Array  # float[4]  H(X) of D, HA, BT, TVF
    norm_entropy: Array  # float[4]  H(X) / log|X|
    mi: Array  # float[6]  I(X_i; X_j)
    g: Array  # float[6]  G statistic 2 N I
    dof: Array  # float[6]  (|X_i| - 1)(|X_j| - 1)
    p_value: Array  # float[6]  chi-square tail probability of G
    coef: Array  # float[6]  C(X_i, X_j) = H(X_i)/log|X_i| - H(X_j)/log|X_j|
    dependent: Array  # bool[6]  p_value < alpha_dep
    direction: Array  # int32[6]  +1: X_i -> X_j, -1: X_j -> X_i, 0: independent or undetermined


def intratemporal_graph(x: Array, valid: Array, alpha_dep, alpha_c) -> Intratemporal:
    """The intratemporal graph ``G_0`` (paper §4.1, eq. Coef_entropy; SPEC §6.1).

    For every pair (X_i, X_j), i < j, of observation variables at t: the G-test of independence
    (:func:`g_test`) at level ``alpha_dep``; a dependent pair is oriented by the causal coefficient
    ``C(X_i, X_j) = H(X_i)/log|X_i| - H(X_j)/log|X_j|``: ``C > alpha_c`` gives X_i -> X_j,
    ``C < -alpha_c`` gives X_j -> X_i (antisymmetry), otherwise the direction is undetermined.

    Args:
      x: int32[N, 4] observations (D, HA, BT, TVF).
      valid: bool[N] sample mask.
      alpha_dep: level of the G-test (``phase1.alpha_dep``).
      alpha_c: orientation threshold (``phase1.alpha_c``).

    Returns:
      :class:`Intratemporal` (shapes [4] and [6]).
    """
    w = valid.astype(jnp.result_type(float))
    h = jnp.stack([entropy_of(x[:, i], OBS_CARDS[i], w) for i in range(4)])
    hn = h / jnp.log(jnp.asarray(OBS_CARDS, h.dtype))
    stats = [g_statistic(joint_counts([(x[:, i], OBS_CARDS[i]), (x[:, j], OBS_CARDS[j])], w))
             for i, j in PAIRS]
    mi, g, dof = (jnp.stack(s) for s in zip(*stats, strict=True))
    p = chi2_sf(g, dof)  # one vectorised gammaincc (it is slow to compile)
    coef = jnp.stack([hn[i] - hn[j] for i, j in PAIRS])
    dependent = p < alpha_dep
    direction = jnp.where(coef > alpha_c, 1, jnp.where(coef < -alpha_c, -1, 0))
    direction = jnp.where(dependent, direction, 0).astype(jnp.int32)
    return Intratemporal(h, hn, mi, g, dof, p, coef, dependent, direction)
