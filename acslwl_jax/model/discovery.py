"""Phase 1: causal discovery from random interaction (SPEC §6.1; paper §4.1 and §5 phase 1).

The paper's first phase ("Learning to Detour Overall Process", 1.a-1.c):

1. *Random action execution* in the barrier-free world: every step draws the joint action
   (SF, SA) uniformly over the 5 x 11 categories and the continuous step uniformly inside them
   (:func:`collect`). An episode restarts at the start state when the target is reached or after
   ``t_max`` steps.
2. *Learning the DDN structure*:

   * the intratemporal graph ``G_0`` over the observation variables at t: a pair is dependent when
     the G-test of independence rejects at level ``phase1.alpha_dep``
     (``G = 2 N I(X;Y)``, chi-square with ``(|X|-1)(|Y|-1)`` degrees of freedom); a dependent pair
     is oriented by the entropy causal coefficient (paper eq. ``Coef_entropy``)::

         C(X, Y) = H(X) / log|X| - H(Y) / log|Y|,

     ``C(X, Y) > alpha_c  =>  X -> Y`` (Definition "Causal Coefficients", property 2: the larger
     C(X, Y), the more truthful X -> Y; after Janzing et al. (IGCI), a cause has the higher
     normalised entropy), ``|C| <= alpha_c`` leaves the direction undetermined
     (:func:`intratemporal_graph`);
   * the intertemporal parents of each ``Obs_{t+1}`` by forward selection on the normalised
     transfer entropy (paper eq. ``Transfer_Entr_norm``)::

         NormT_{(Act, O) -> Obs} = (H(Obs'|Obs) - H(Obs'|Obs, Act, O)) / H(Obs'|Obs),

     starting from ``{Obs_t}`` and adding, one at a time, the candidate (SF, SA or another
     observation variable at t) with the largest partial reduction
     ``(H(Obs'|Obs, S) - H(Obs'|Obs, S, c)) / H(Obs'|Obs)`` while it is ``>= phase1.min_gain``
     (:func:`subset_conditional_entropies`, :func:`forward_select`).
3. *CPT parameters* by MLE or MAP from counts over the learned parents (:func:`estimate_cpt`),
   laid out as the DDN's ``T_X[x', x, sf, sa, h]`` (SPEC §2).

All estimators are plug-in estimators from counts (natural logs). Counting is a scatter-add
(``jax.ops.segment_sum``) over a flat joint index; there is no Python loop over samples or steps.
Everything of one seed is one jit-able function (:func:`discover_seed`), vmapped over seeds by
:func:`acslwl_jax.engine.phase1.run_phase1`, which loops over seed chunks on the host (``experiment.chunk_size``).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import spaces
from acslwl_jax.vocab import ACTION_NAMES, OBS_CARDS, OBS_NAMES

Array = jax.Array

__all__ = [
    "ACTION_NAMES",
    "CANDIDATE_NAMES",
    "OBS_NAMES",
    "PAIRS",
    "PHASE1_FOLD",
    "Hyper",
    "Intratemporal",
    "Samples",
    "Selection",
    "SeedDiscovery",
    "Static",
    "collect",
    "conditional_entropy",
    "analyse",
    "discover_batch",
    "discover_seed",
    "entropy_from_counts",
    "entropy_of",
    "estimate_cpt",
    "forward_select",
    "chi2_sf",
    "g_statistic",
    "g_test",
    "intratemporal_graph",
    "joint_counts",
    "mutual_information",
    "norm_transfer_entropy",
    "phase1_keys",
    "subset_conditional_entropies",
    "to_ddn",
    "transfer_entropy",
]

#: Sources of an intertemporal edge, the columns of every parent mask: actions, then Obs_t.
CANDIDATE_NAMES = ACTION_NAMES + OBS_NAMES  # ("SF", "SA", "D", "HA", "BT", "TVF")
#: The 6 unordered pairs (i < j) of observation variables tested for G_0.
PAIRS = tuple(itertools.combinations(range(4), 2))
#: ``fold_in`` index of the phase-1 key under a seed's key (phase-2 epochs use 0..max_epochs-1).
PHASE1_FOLD = 2**20
#: H(Obs'|Obs) at or below this (nats) means Obs' is (empirically) determined: nothing is selected.
H_BASE_EPS = 1e-6


# --------------------------------------------------------------------------------------------
# 1. Random interaction
# --------------------------------------------------------------------------------------------


class Samples(NamedTuple):
    """Transitions of one agent's random interaction (add a leading seed axis under vmap)."""

    x: Array  # int32[steps, 4]  discrete observation (D, HA, BT, TVF) at t
    action: Array  # int32[steps, 2]  action categories (SF, SA) at t
    x_next: Array  # int32[steps, 4]  discrete observation at t+1
    valid: Array  # bool[steps]  the transition comes from a live (not done) state


def collect(key: Array, env_params: env_lib.EnvParams, steps: int, t_max: int) -> Samples:
    """Random interaction with the environment (paper §5, phase 1.a).

    Every step draws ``sf ~ U{0..4}``, ``sa ~ U{0..10}`` independently and uniformly, sends the
    continuous value drawn uniformly inside the categories (``spaces.action_to_continuous``) to
    ``env.step`` and records ``(x_t, (sf, sa), x_{t+1})`` discretised by
    ``spaces.discretize_observation``. An episode restarts at the start state after the step that
    reaches the target or that is its ``t_max``-th. One ``lax.scan`` over ``steps``.

    Args:
      key: PRNG key of this agent's phase 1.
      env_params: the world (phase 1 uses it without the fence, see :meth:`Static.env_params`).
      steps: number of transitions (static).
      t_max: episode length limit (static), ``>= 1``.

    Returns:
      :class:`Samples` with ``x``, ``x_next`` int32[steps, 4], ``action`` int32[steps, 2],
      ``valid`` bool[steps] (always True here: a finished episode restarts at once).
    """
    key_reset, key_sf, key_sa, key_cont, key_env = jax.random.split(key, 5)
    sf = jax.random.randint(key_sf, (steps,), 0, spaces.N_SF, dtype=jnp.int32)
    sa = jax.random.randint(key_sa, (steps,), 0, spaces.N_SA, dtype=jnp.int32)
    action = jnp.stack([sf, sa], axis=-1)  # (steps, 2)
    cont = spaces.action_to_continuous(key_cont, action)  # (steps, 2)
    env_keys = jax.random.split(key_env, steps)

    state0 = env_lib.reset(key_reset, env_params)
    x0 = spaces.discretize_observation(env_lib.observe(state0, env_params), env_params)

    def body(carry, inputs):
        state, x = carry
        k, u = inputs
        new_state, _ = env_lib.step(k, state, u, env_params)
        x_next = spaces.discretize_observation(env_lib.observe(new_state, env_params), env_params)
        restart = new_state.done | (new_state.t >= t_max)
        after = jax.tree.map(lambda s0, s: jnp.where(restart, s0, s), state0, new_state)
        x_after = jnp.where(restart, x0, x_next)
        return (after, x_after), (x, x_next, jnp.logical_not(state.done))

    _, (xs, x_nexts, valid) = jax.lax.scan(body, (state0, x0), (env_keys, cont))
    return Samples(x=xs, action=action, x_next=x_nexts, valid=valid)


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


# --------------------------------------------------------------------------------------------
# One seed
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Static:
    """What sets a shape or selects code in phase 1 (hashable; fixed before tracing).

    The barrier-free world is static too (``env``, a tuple of ``make_env_params`` keyword
    arguments): compiled as constants, the inactive BarrierImpact folds away, which made the
    interaction several times faster on CPU than with the world as a traced argument.
    """

    steps: int  # phase1.steps
    t_max: int  # experiment.t_max
    estimator: str  # phase1.estimator
    env: tuple = ()  # ((name, value), ...) keyword arguments of env.make_env_params

    def env_params(self) -> env_lib.EnvParams:
        """The world of this config, always without the fence (phase 1 is barrier-free)."""
        return env_lib.make_env_params(**{**dict(self.env), "barrier": False})


class Hyper(NamedTuple):
    """Numeric phase-1 parameters (a pytree of scalars)."""

    alpha_dep: Array  # float[]  phase1.alpha_dep
    alpha_c: Array  # float[]  phase1.alpha_c
    min_gain: Array  # float[]  phase1.min_gain
    prior_count: Array  # float[]  phase1.prior_count


class SeedDiscovery(NamedTuple):
    """What phase 1 learns for one seed (a leading seed axis when batched)."""

    cpts: tuple  # 4 x float[|X|, |X|, 5, 11]  T_X[x', x, sf, sa] (D, HA, BT, TVF)
    col_counts: tuple  # 4 x float[|X|, 5, 11]  n(x, sf, sa) of the data (visited columns)
    intra: Intratemporal  # G_0 tests: [4] and [6]
    parents: Array  # bool[4, 6]  parents of X_{t+1} over CANDIDATE_NAMES (own X_t always True)
    gain: Array  # float[4, 6]  partial NormT gain at selection (own X_t: I(X';X)/H(X'))
    rank: Array  # int32[4, 6]  order of selection; own X_t = 0; not selected = -1
    h_next: Array  # float[4]  H(X_{t+1})
    h_base: Array  # float[4]  H(X_{t+1} | X_t)
    norm_t: Array  # float[4]  NormT of the selected set
    n_valid: Array  # float[]  number of valid transitions


def _intertemporal(samples: Samples, hyper: Hyper, estimator: str):
    """Forward selection and CPT of every X_{t+1} from one dense joint table per target."""
    w = samples.valid.astype(jnp.result_type(float))
    x, a, xn = samples.x, samples.action, samples.x_next
    parent_cols = [(x[:, i], OBS_CARDS[i]) for i in range(4)]
    parent_cols += [(a[:, 0], spaces.N_SF), (a[:, 1], spaces.N_SA)]
    # Table axes: 0 = X_{t+1}, 1..4 = D, HA, BT, TVF at t, 5 = SF, 6 = SA.
    axis_of = {"SF": 5, "SA": 6, "D": 1, "HA": 2, "BT": 3, "TVF": 4}
    out = {k: [] for k in ("cpts", "col", "parents", "gain", "rank", "h_next", "h_base", "norm_t")}
    for j, name in enumerate(OBS_NAMES):
        counts = joint_counts([(xn[:, j], OBS_CARDS[j])] + parent_cols, w)
        cands = [c for c in CANDIDATE_NAMES if c != name]  # 5 candidates
        hc = subset_conditional_entropies(counts, 0, (axis_of[name],),
                                          tuple(axis_of[c] for c in cands))
        sel = forward_select(hc, hyper.min_gain)
        h_next = entropy_from_counts(counts, (0,))
        own = jnp.where(h_next > H_BASE_EPS, (h_next - sel.h_base) / jnp.where(
            h_next > H_BASE_EPS, h_next, 1.0), 0.0)
        idx = {c: k for k, c in enumerate(cands)}
        mask = jnp.stack([jnp.array(True) if c == name else sel.mask[idx[c]]
                          for c in CANDIDATE_NAMES])
        gain = jnp.stack([own if c == name else sel.gain[idx[c]] for c in CANDIDATE_NAMES])
        rank = jnp.stack([jnp.array(0, jnp.int32) if c == name else sel.rank[idx[c]]
                          for c in CANDIDATE_NAMES])
        rank = jnp.where(mask, rank, -1)
        others = tuple(axis_of[o] for o in OBS_NAMES if o != name)
        reduced = jnp.sum(counts, axis=others)  # (|X'|, |X|, 5, 11)
        cpt = estimate_cpt(reduced, sel.mask[idx["SF"]], sel.mask[idx["SA"]], estimator,
                           hyper.prior_count)
        out["cpts"].append(cpt)
        out["col"].append(jnp.sum(reduced, axis=0))
        out["parents"].append(mask)
        out["gain"].append(gain)
        out["rank"].append(rank)
        out["h_next"].append(h_next)
        out["h_base"].append(sel.h_base)
        out["norm_t"].append(sel.norm_t)
    return out


def analyse(samples: Samples, hyper: Hyper, static: Static) -> SeedDiscovery:
    """Structure and CPTs of one agent from its transitions (phase 1.b and 1.c).

    Args:
      samples: :class:`Samples` of one agent (no seed axis).
      hyper: :class:`Hyper` numeric parameters.
      static: :class:`Static` (only ``estimator`` is used here).

    Returns:
      :class:`SeedDiscovery`.
    """
    intra = intratemporal_graph(samples.x, samples.valid, hyper.alpha_dep, hyper.alpha_c)
    inter = _intertemporal(samples, hyper, static.estimator)
    return SeedDiscovery(
        cpts=tuple(inter["cpts"]),
        col_counts=tuple(inter["col"]),
        intra=intra,
        parents=jnp.stack(inter["parents"]),
        gain=jnp.stack(inter["gain"]),
        rank=jnp.stack(inter["rank"]),
        h_next=jnp.stack(inter["h_next"]),
        h_base=jnp.stack(inter["h_base"]),
        norm_t=jnp.stack(inter["norm_t"]),
        n_valid=jnp.sum(samples.valid.astype(jnp.result_type(float))),
    )


def discover_seed(key: Array, env_params: env_lib.EnvParams, hyper: Hyper, static: Static
                  ) -> SeedDiscovery:
    """Phase 1 of one agent: random interaction (:func:`collect`), then :func:`analyse`.

    Args:
      key: the phase-1 PRNG key of the seed (:func:`phase1_keys`).
      env_params: the barrier-free world (:meth:`Static.env_params`).
      hyper: :class:`Hyper` numeric parameters.
      static: :class:`Static` (steps, t_max, estimator).

    Returns:
      :class:`SeedDiscovery`.
    """
    return analyse(collect(key, env_params, static.steps, static.t_max), hyper, static)


def discover_batch(keys: Array, hyper: Hyper, static: Static) -> SeedDiscovery:
    """:func:`discover_seed` for a batch of seeds in the world ``static.env_params()``.

    Two jitted calls (cached per static config and batch shape): the interaction, ``vmap``-ped
    over seeds (the scan's per-step cost is shared), then the statistics, seed after seed with
    ``lax.map``, because one seed's count tables (up to ~0.5 M cells) stay in cache while a
    vmapped batch of them does not. Each seed's result depends only on its key.

    Args:
      keys: key[n] phase-1 keys.
      hyper: :class:`Hyper`.
      static: :class:`Static` (shapes, estimator and the world, compiled as constants).

    Returns:
      :class:`SeedDiscovery` with a leading axis n.
    """
    collect_fn, analyse_fn = _batched(static)
    return analyse_fn(collect_fn(keys), hyper)


@functools.lru_cache(maxsize=8)
def _batched(static: Static):
    """The two jitted halves of :func:`discover_batch` for one static config."""
    env_params = static.env_params()
    collect_fn = jax.jit(jax.vmap(lambda key: collect(key, env_params, static.steps,
                                                      static.t_max)))
    analyse_fn = jax.jit(lambda samples, hyper: jax.lax.map(
        lambda smp: analyse(smp, hyper, static), samples))
    return collect_fn, analyse_fn


def to_ddn(cpts) -> ddn_lib.DDN:
    """A DDN (SPEC §2 layout) from phase-1 CPTs ``T[x', x, sf, sa]`` (any leading batch axes).

    The HV slice h = 1 is a copy of h = 0, ``hv`` is all zeros and both masks are False: the
    learned model has no hidden variable.

    Args:
      cpts: 4 arrays float[..., |X|, |X|, 5, 11] (D, HA, BT, TVF).

    Returns:
      :class:`acslwl_jax.model.ddn.DDN` with cpts float[..., |X|, |X|, 5, 11, 2],
      hv float[..., 5, 11, 2, 2], masks bool[..., 4].
    """
    cpts = tuple(jnp.asarray(t) for t in cpts)
    batch = cpts[0].shape[:-4]
    dtype = cpts[0].dtype
    return ddn_lib.DDN(
        cpts=tuple(jnp.repeat(t[..., None], ddn_lib.N_HV, axis=-1) for t in cpts),
        hv=jnp.zeros(batch + ddn_lib.HV_SHAPE, dtype),
        parents=jnp.zeros(batch + (4,), bool),
        children=jnp.zeros(batch + (4,), bool),
    )


# --------------------------------------------------------------------------------------------
# The batch
# --------------------------------------------------------------------------------------------


def phase1_keys(root_seed: int, start: int, stop: int) -> Array:
    """Phase-1 keys of seeds [start, stop): ``fold_in(fold_in(PRNGKey(seed), i), 2**20)``. key[n].

    Seed i's key ``fold_in(PRNGKey(seed), i)`` is the one phase 2 folds epochs 0, 1, ... into;
    phase 1 folds in ``PHASE1_FOLD = 2**20`` so its stream never meets an epoch's.
    """
    root = jax.random.PRNGKey(root_seed)
    idx = jnp.arange(start, stop, dtype=jnp.uint32)
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(root, i), PHASE1_FOLD))(idx)
