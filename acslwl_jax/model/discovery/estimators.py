"""Plug-in estimators from counts (natural logs): joint counts, entropies, mutual information and the
(normalised) transfer entropy of paper eq. ``Transfer_Entr_norm``.

Counting is a scatter-add (``jax.ops.segment_sum``) over a flat joint index; no Python loop over
samples. Every function is jit-able and works on one agent's data (vmap for a batch).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Array = jax.Array

#: H(Obs'|Obs) at or below this (nats) means Obs' is (empirically) determined: nothing is selected.
H_BASE_EPS = 1e-6


# --------------------------------------------------------------------------------------------
# 2. Plug-in estimators from counts
# --------------------------------------------------------------------------------------------


def _weights(codes: Array, weights) -> Array:
    dtype = jnp.result_type(float)
    if weights is None:
        return jnp.ones(jnp.shape(codes), dtype)
    return jnp.asarray(weights).astype(dtype)


def joint_counts(columns, weights=None) -> Array:
    """Dense joint count table of categorical columns (a scatter-add over the flat joint index).

    ``counts[c_1, ..., c_k] = sum_i w_i [x_{i,1} = c_1, ..., x_{i,k} = c_k]``, computed with
    ``segment_sum`` over ``code_i = ((x_{i,1} * n_2 + x_{i,2}) * n_3 + ...)``.

    Args:
      columns: sequence of ``(codes, card)``: ``codes`` int[N] in ``0..card-1``, ``card`` a
        static int.
      weights: optional float[N] (e.g. a validity mask); default all ones.

    Returns:
      float[card_1, ..., card_k] (the default float dtype).
    """
    columns = list(columns)
    cards = tuple(int(c) for _, c in columns)
    code = jnp.zeros(jnp.shape(columns[0][0]), jnp.int32)
    for codes, card in columns:
        code = code * card + jnp.asarray(codes).astype(jnp.int32)
    w = _weights(code, weights)
    flat = jax.ops.segment_sum(w, code, num_segments=math.prod(cards))
    return flat.reshape(cards)


def _sum_xlogx(counts: Array, axes=None) -> Array:
    """``sum n log n`` over the cells of ``counts`` (0 log 0 = 0); ``axes`` None = all."""
    safe = jnp.where(counts > 0, counts, 1.0)
    return jnp.sum(jnp.where(counts > 0, counts * jnp.log(safe), 0.0), axis=axes)


def entropy_from_counts(counts: Array, keep=None) -> Array:
    """Plug-in entropy of the marginal of a count table on the axes ``keep``.

    ``H = log N - (1/N) sum_c n_c log n_c`` with ``N = sum n`` (natural log; 0 when N = 0).

    Args:
      counts: float[n_1, ..., n_k] joint counts.
      keep: static tuple of axes whose joint entropy is wanted (None = all axes).

    Returns:
      float[] entropy in nats.
    """
    if keep is not None:
        drop = tuple(a for a in range(counts.ndim) if a not in tuple(keep))
        counts = jnp.sum(counts, axis=drop) if drop else counts
    n = jnp.sum(counts)
    safe_n = jnp.where(n > 0, n, 1.0)
    return jnp.where(n > 0, jnp.log(safe_n) - _sum_xlogx(counts) / safe_n, 0.0)


def entropy_of(codes: Array, card: int, weights=None) -> Array:
    """Plug-in entropy ``H(X) = -sum_x p(x) log p(x)``, ``p(x) = n_x / N`` (paper eq. entropy).

    Args:
      codes: int[N] categories in ``0..card-1``.
      card: static number of categories.
      weights: optional float[N] sample weights.

    Returns:
      float[] in nats.
    """
    return entropy_from_counts(joint_counts([(codes, card)], weights))


def conditional_entropy(y: Array, card_y: int, xs, weights=None) -> Array:
    """Plug-in conditional entropy ``H(Y | X_1..X_k) = H(Y, X_1..X_k) - H(X_1..X_k)``.

    Args:
      y: int[N] categories of Y.
      card_y: static cardinality of Y.
      xs: sequence of ``(codes int[N], card)`` conditioning variables (empty: ``H(Y)``).
      weights: optional float[N].

    Returns:
      float[] in nats.
    """
    xs = list(xs)
    if not xs:
        return entropy_of(y, card_y, weights)
    counts = joint_counts([(y, card_y)] + xs, weights)
    return entropy_from_counts(counts) - entropy_from_counts(counts, keep=range(1, len(xs) + 1))


def mutual_information(x: Array, cx: int, y: Array, cy: int, weights=None) -> Array:
    """Plug-in mutual information ``I(X; Y) = H(X) + H(Y) - H(X, Y)`` (>= 0, clipped at 0).

    Args:
      x, y: int[N] categories; cx, cy: their static cardinalities; weights: optional float[N].

    Returns:
      float[] in nats.
    """
    counts = joint_counts([(x, cx), (y, cy)], weights)
    mi = entropy_from_counts(counts, (0,)) + entropy_from_counts(counts, (1,))
    return jnp.maximum(mi - entropy_from_counts(counts), 0.0)


def transfer_entropy(y_next: Array, card_y: int, past, extra, weights=None) -> Array:
    """Transfer entropy with lag 1 (paper Definition "Transfer entropy", eq. Coef_transfer_entropy).

    ``T_{X -> Y} = H(Y_{t+1} | past) - H(Y_{t+1} | past, X_t)`` where ``past`` holds ``Y_t`` (and
    whatever else is conditioned on already) and ``extra`` the driving variables ``X_t``.

    Args:
      y_next: int[N] ``Y_{t+1}``; card_y: its cardinality.
      past: sequence of ``(codes, card)``, e.g. ``[(y, card_y)]``.
      extra: sequence of ``(codes, card)``: the variables whose information transfer is measured.
      weights: optional float[N].

    Returns:
      float[] in nats (>= 0 up to round-off).
    """
    past, extra = list(past), list(extra)
    return (conditional_entropy(y_next, card_y, past, weights)
            - conditional_entropy(y_next, card_y, past + extra, weights))


def norm_transfer_entropy(y_next: Array, card_y: int, past, extra, weights=None) -> Array:
    """Normalised transfer entropy (paper eq. Transfer_Entr_norm).

    ``NormT_{(Act, O) -> Obs} = (H(Obs'|Obs) - H(Obs'|Obs, Act, O)) / H(Obs'|Obs)``, the share of
    the entropy of ``Obs'`` left by ``past`` that ``extra`` removes; 0 when ``H(Obs'|past) = 0``.

    Args: as :func:`transfer_entropy`.

    Returns:
      float[] in [0, 1].
    """
    past, extra = list(past), list(extra)
    base = conditional_entropy(y_next, card_y, past, weights)
    full = conditional_entropy(y_next, card_y, past + extra, weights)
    safe = jnp.where(base > H_BASE_EPS, base, 1.0)
    return jnp.where(base > H_BASE_EPS, (base - full) / safe, 0.0)
