"""Structure search and CPTs: the intertemporal parents of each ``Obs_{t+1}`` by forward selection on
the normalised transfer entropy (paper eq. ``Transfer_Entr_norm``), and CPT estimation by MLE or MAP
from counts over the learned parents, laid out as the DDN's ``T_X[x', x, sf, sa]`` (SPEC §2).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from acslwl_jax.model.discovery.estimators import H_BASE_EPS, entropy_from_counts  # noqa: F401

Array = jax.Array


# --------------------------------------------------------------------------------------------
# 4. Intertemporal parents: forward selection on NormT
# --------------------------------------------------------------------------------------------


def subset_conditional_entropies(counts: Array, target_axis: int, base_axes, cand_axes) -> Array:
    """``H(T | B, S)`` for every subset S of the candidates, from one dense joint count table.

    With ``S(A) = sum_cells n log n`` over the marginal table on the axes A and ``N`` the total,
    ``H(T | K) = (S(K) - S(K + {T})) / N``. Subset ``s`` (an integer bitmask) holds candidate
    ``k`` iff bit ``k`` of ``s`` is set. All ``2^(m+1)`` marginals come from one *extended*
    table: every candidate axis and the target axis get one extra slot holding the sum over that
    axis (appended axis by axis, so slot combinations hold the multiple sums), ``n log n`` is
    taken cell-wise once, and each axis is contracted with the indicator of its two blocks
    (values ``0..c-1`` = kept, the extra slot = summed out). A fixed number of array operations
    (it compiles fast) with no Python branch on data, so :func:`forward_select` that follows is
    jit/vmap-able. Axes that are neither target, base nor candidate are summed out first.

    Args:
      counts: float[...] joint counts.
      target_axis: static axis of the target ``T = Obs_{t+1}``.
      base_axes: static tuple of axes always conditioned on (``Obs_t``).
      cand_axes: static tuple of the m candidate axes.

    Returns:
      float[2^m]: ``hc[s] = H(T | base, candidates in s)`` (nats, clipped at 0).
    """
    base_axes, cand_axes = tuple(base_axes), tuple(cand_axes)
    order = (target_axis,) + cand_axes + base_axes
    drop = tuple(a for a in range(counts.ndim) if a not in order)
    kept = [a for a in range(counts.ndim) if a in order]
    t = jnp.sum(counts, axis=drop) if drop else counts
    t = jnp.transpose(t, [kept.index(a) for a in order])  # (T, c_1..c_m, base...)
    n = jnp.sum(t)
    m = len(cand_axes)
    for ax in range(m + 1):  # extend the target and candidate axes with a "sum" slot
        t = jnp.concatenate([t, jnp.sum(t, axis=ax, keepdims=True)], axis=ax)
    f = jnp.where(t > 0, t * jnp.log(jnp.where(t > 0, t, 1.0)), 0.0)
    f = jnp.sum(f, axis=tuple(range(m + 1, f.ndim)))  # base axes are always kept
    for _ in range(m + 1):  # block indicator: column 0 = kept (0..c-1), 1 = summed (slot c)
        size = f.shape[0]
        ind = jnp.stack([jnp.arange(size) < size - 1, jnp.arange(size) == size - 1], axis=1)
        f = jnp.tensordot(f, ind.astype(f.dtype), axes=([0], [0]))  # moves the axis to the end
    # f[target_block, block_1, ..., block_m]; block 0 = kept.
    s_idx = jnp.arange(2**m)
    blocks = [jnp.where((s_idx >> k) & 1 == 1, 0, 1) for k in range(m)]  # kept -> block 0
    joint = f[(jnp.zeros_like(s_idx),) + tuple(blocks)]  # S(K + {T})
    cond = f[(jnp.ones_like(s_idx),) + tuple(blocks)]  # S(K)
    safe_n = jnp.where(n > 0, n, 1.0)
    return jnp.maximum((cond - joint) / safe_n, 0.0)


class Selection(NamedTuple):
    """Result of the forward selection of one target (m candidates)."""

    mask: Array  # bool[m]  selected candidates
    gain: Array  # float[m]  partial NormT reduction when the candidate was added (0 if not)
    rank: Array  # int32[m]  1-based order of selection, 0 if not selected
    h_base: Array  # float[]  H(Obs'|Obs)
    h_final: Array  # float[]  H(Obs'|Obs, selected)
    norm_t: Array  # float[]  NormT of the selected set = (h_base - h_final) / h_base


def forward_select(hc: Array, min_gain) -> Selection:
    """Forward selection on the normalised transfer entropy (paper §4.1, eq. Transfer_Entr_norm).

    With ``H_0 = hc[0] = H(Obs'|Obs)`` and the selected set S (initially empty), repeat at most m
    times: for each candidate c not in S, the partial reduction
    ``g(c) = (H(Obs'|Obs, S) - H(Obs'|Obs, S + c)) / H_0``; take ``c* = argmax g`` (ties: lowest
    index); if ``g(c*) >= min_gain`` add it, otherwise stop. Afterwards
    ``NormT(S) = (H_0 - H(Obs'|Obs, S)) / H_0 = sum of the gains``. When ``H_0 <= 1e-6`` nothing
    is selected (Obs' is already determined by Obs). Fixed-size bitmask arithmetic: jit/vmap-able.

    Args:
      hc: float[2^m] from :func:`subset_conditional_entropies`.
      min_gain: stopping threshold (``phase1.min_gain``).

    Returns:
      :class:`Selection`.
    """
    m = int(round(math.log2(hc.shape[-1])))
    bits = jnp.asarray([1 << k for k in range(m)], jnp.int32)
    h0 = hc[0]
    informative = h0 > H_BASE_EPS
    safe_h0 = jnp.where(informative, h0, 1.0)
    s = jnp.zeros((), jnp.int32)
    going = informative
    gain = jnp.zeros((m,), hc.dtype)
    rank = jnp.zeros((m,), jnp.int32)
    for it in range(m):
        inside = (s & bits) != 0
        g = (hc[s] - hc[s | bits]) / safe_h0
        g = jnp.where(inside, -jnp.inf, g)
        best = jnp.argmax(g)
        take = going & (g[best] >= min_gain)
        onehot = jnp.arange(m) == best
        gain = jnp.where(take & onehot, g[best], gain)
        rank = jnp.where(take & onehot, it + 1, rank)
        s = jnp.where(take, s | bits[best], s)
        going = take
    h_final = hc[s]
    norm_t = jnp.where(informative, (h0 - h_final) / safe_h0, 0.0)
    return Selection((s & bits) != 0, gain, rank, h0, h_final, norm_t)


# --------------------------------------------------------------------------------------------
# 5. CPTs
# --------------------------------------------------------------------------------------------


def estimate_cpt(counts: Array, use_sf, use_sa, estimator: str, prior_count) -> Array:
    """CPT ``T[x', x, sf, sa]`` from counts over the learned parents (paper §5, phase 1.c).

    Parents not selected are marginalised: their axis of the counts is summed and broadcast back,
    so the tensor is constant along it. With ``n = n(x', col)`` and ``N = sum_x' n(x', col)``
    for a column ``col`` of the parents:

    * ``mle``: ``theta = n / N``; a column without data (N = 0) is uniform ``1 / |X|``;
    * ``map``: ``theta = (n + c / |X|) / (N + c)`` with ``c = prior_count`` - the posterior mean
      under a symmetric Dirichlet prior of total pseudo-count c (``c/|X|`` per value), i.e.
      additive smoothing; a column without data gets the prior mean ``1 / |X|``.

    Args:
      counts: float[|X|, |X|, 5, 11] counts ``n(x', x, sf, sa)`` (other observed parents
        already summed out).
      use_sf, use_sa: bool[] whether SF / SA are learned parents.
      estimator: "mle" | "map" (static).
      prior_count: float[] Dirichlet pseudo-count ``c`` (``phase1.prior_count``).

    Returns:
      float[|X|, |X|, 5, 11], column-stochastic over axis 0.
    """
    counts = jnp.where(use_sf, counts, jnp.broadcast_to(jnp.sum(counts, 2, keepdims=True),
                                                        counts.shape))
    counts = jnp.where(use_sa, counts, jnp.broadcast_to(jnp.sum(counts, 3, keepdims=True),
                                                        counts.shape))
    k = counts.shape[0]
    col = jnp.sum(counts, axis=0, keepdims=True)
    if estimator == "mle":
        safe = jnp.where(col > 0, col, 1.0)
        return jnp.where(col > 0, counts / safe, 1.0 / k)
    if estimator == "map":
        c = jnp.asarray(prior_count, counts.dtype)
        denom = col + c
        safe = jnp.where(denom > 0, denom, 1.0)
        return jnp.where(denom > 0, (counts + c / k) / safe, 1.0 / k)
    raise ValueError(f"phase1.estimator must be mle or map, got {estimator!r}")
