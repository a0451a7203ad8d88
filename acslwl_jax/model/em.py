"""CPT estimation of the hidden variable by hard weighted EM (SPEC §5, paper §5.2, Algorithm 1).

After a detection (SPEC §4) the DDN gets a binary hidden variable HV_t with parents pa(HV) (the
``parents`` mask over x_t) and children (the ``children`` mask over x_{t+1}). Its parameters are

    theta_HV[pa] = P(HV_t = 1 | pa(HV)_t)                       (ddn.DDN.hv, float[5, 11, 2, 2])
    T_c[x', x, sf, sa, h] = P(c_{t+1} = x' | c_t = x, a_t, HV_t = h)   for every child c

and they are learned from one seed's data set of N transitions ``(x_i, a_i, x'_i)`` with the
probability of influence ``IP_HV_i`` (SPEC §3) and the realised utilities ``U_i``.

Algorithm 1 (hard weighted EM), as resolved in SPEC §5:

1. weights ``w_0 = 1``, ``w_i = 1 + |U_{i-1} - U_i|`` (``transition_weights``);
2. E-step 0: ``HV_i = 1[IP_HV_i > 0.5]`` (or ``HV_i ~ Bernoulli(IP_HV_i)``; ``initial_assignment``);
3. M-step (``m_step``): weighted counts, MAP blend with pseudo-count ``kappa``::

       n_HV[pa, h]          = sum_i w_i 1[pa_i = pa, HV_i = h]           (masked parents only)
       theta_HV[pa]         = (n_HV[pa, 1] + kappa / 2) / (n_HV[pa] + kappa),  0.5 if n_HV[pa] = 0
       n_c[x', x, a, h]     = sum_i w_i 1[x'_{i,c} = x', x_{i,c} = x, a_i = a, HV_i = h]
       T_c[:, x, a, h]      = (n_c[:, x, a, h] + kappa T0_c[:, x, a]) / (n_c[., x, a, h] + kappa),
                              T0_c[:, x, a] if n_c[., x, a, h] = 0,

   with T0_c the CPT before the HV was added (``prior.cpts[c][..., 0]``). By default the h = 0
   slice stays T0_c (``update_hv0 = False``); a non-child keeps T0 in both slices;
4. E-step t (``e_step``):
   ``HV_i = argmax_h P(h | pa_i) prod_{c child} T_c[x'_{i,c}, x_{i,c}, a_i, h]``
   under the previous parameters (ties -> 0);
5. repeat 3-4 while the largest absolute parameter change exceeds ``tol`` and fewer than
   ``max_iters`` iterations have run (``fit_hard``: one ``lax.while_loop``).

Hard EM is coordinate ascent on the MAP objective (``map_objective``)::

    J(z, theta) = sum_i w_i [log P(z_i | pa_i) + sum_{c child} log T_c[x'_{i,c}, x_{i,c}, a_i, z_i]]
                  + kappa sum_{pa} [1/2 log theta_HV[pa] + 1/2 log(1 - theta_HV[pa])]
                  + kappa sum_{free child columns} sum_{x'} T0_c[x', x, a] log T_c[x', x, a, h]

(the first line is the weighted complete-data log-likelihood ``complete_loglik``): the E-step
maximises J over z for fixed theta, the M-step maximises J over theta for fixed z (the blend above
is its exact maximiser, and a column without data is maximised by its prior), so J never
decreases; with ``kappa = 0`` J is the complete-data log-likelihood itself.

``fit_gradient`` is the soft counterpart: from the same M-step-0 estimate it maximises the
weighted *marginal* log-likelihood (HV summed out, ``marginal_loglik``) plus the same pseudo-count
prior by Adam on logits.

**HV estimator** (``hv_estimator``, SPEC §5): ``"map"`` is the blend above; ``"mle"`` drops the
uniform pseudo-count of the HV table only, ``theta_HV[pa] = n_HV[pa, 1] / n_HV[pa]`` (0.5 where
``n_HV[pa] = 0``); the children keep their ``kappa`` blend.

**Data across epochs** (``em.data``, SPEC §6; the engine passes the data and ``extra``):

* ``epoch``: the fit sees the last epoch's N = T transitions only;
* ``cumulative``: the fit sees every epoch's transitions since epoch 0 (a buffer of
  ``T * max_epochs`` transitions per seed, bounded by ``experiment.max_epochs``), and every E-step
  re-imputes HV for all of them;
* ``posterior`` (sequential Bayesian updating): the fit sees the last epoch only, and the weighted
  counts of every previous fit, taken under that fit's *final* hard imputation, join the prior as
  pseudo-counts ``N^{(e-1)} = sum_{q < e} n^{(q)}(z^{(q)})`` (:class:`Counts`, ``extra``)::

      theta_HV[pa]     = (n_HV[pa, 1] + N_HV[pa, 1] + kappa / 2) / (n_HV[pa] + N_HV[pa] + kappa)
      T_c[:, x, a, h]  = (n_c[:, x, a, h] + N_c[:, x, a, h] + kappa T0_c[:, x, a])
                         / (n_c[., x, a, h] + N_c[., x, a, h] + kappa)

  (``mle``: the HV table without ``kappa / 2`` and ``kappa``). It differs from ``cumulative`` only
  in that old transitions keep the imputation of the fit they entered: memory is O(table size), not
  O(epochs * T), and old data are never re-imputed under the new parameters. When the hard
  imputations of the old transitions would not change, the two give the same parameters
  (``tests/test_em.py``).

All logs are natural and take ``max(p, 1e-12)`` (SPEC §3 numerical policy). Every function is
jit-able and vmap-able over seeds (masks, kappa and tol are data; ``init``, ``method``,
``max_iters``, ``steps`` are static), and dtype-agnostic (the prior's float dtype is used).
Shapes: N transitions; observation variables ordered (D, HA, BT, TVF), cardinalities
(5, 11, 2, 2); actions (sf, sa) with cardinalities (5, 11).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from acslwl_jax.model import em_tying
from acslwl_jax.model.ddn import DDN
from acslwl_jax.types import Array
from acslwl_jax.vocab import N_SA, N_SF, OBS_CARDS

P_FLOOR = 1e-12  # probability floor before every log (SPEC §3)
INITS = ("threshold", "sample")
HV_ESTIMATORS = ("map", "mle")
METHODS = ("hard", "gradient")
TYINGS = em_tying.TYINGS


class Transitions(NamedTuple):
    """One seed's data set of N transitions (N static; pad with ``valid = False``).

    Attributes:
      x: int32[N, 4], x_i = (D, HA, BT, TVF) at time t.
      x_next: int32[N, 4], x'_i at time t+1.
      action: int32[N, 2], a_i = (sf, sa) categories.
      ip_hv: float[N], probability of influence IP_HV_i = P(HV = 1 | C_U) (SPEC §3).
      utility: float[N], realised utility U_i of transition i (of the observation it produced).
      valid: bool[N], False for padding and for steps after the episode ended.
      first: bool[N], True at the first transition of an epoch (its weight is 1).
    """

    x: Array
    x_next: Array
    action: Array
    ip_hv: Array
    utility: Array
    valid: Array
    first: Array


class EMParams(NamedTuple):
    """Traced EM settings (a pytree, so a study can vmap over them).

    Attributes:
      kappa: float scalar, MAP pseudo-count (``em.kappa``; 0 = MLE).
      tol: float scalar, stop when the largest absolute parameter change is <= tol (``em.tol``).
      tie_l2: float scalar > 0, L2 weight of the shared HV offsets (``em.tie_l2``; ``em.tying``);
        None (no leaf, so an EMParams of kappa and tol alone vmaps as before) means 1.0.
      tie_lr: float scalar > 0, L-BFGS step size (``em.tie_lr``); None means 1.0.
    """

    kappa: Array
    tol: Array
    tie_l2: Array | None = None
    tie_lr: Array | None = None


class Counts(NamedTuple):
    """Weighted sufficient statistics of a fit under a hard imputation (``em.data = posterior``).

    Attributes:
      hv_total: float[5, 11, 2, 2], ``sum_i w_i 1[x_i = x]`` over the full joint of x_t.
      hv_ones: float[5, 11, 2, 2], ``sum_i w_i HV_i 1[x_i = x]``.
      child: 4 arrays ``n_c`` float[|X_c|, |X_c|, 5, 11, 2] (x', x, sf, sa, h).
    """

    hv_total: Array
    hv_ones: Array
    child: tuple


def zero_counts(dtype=float) -> Counts:
    """All-zero :class:`Counts` (no previous fit)."""
    return Counts(jnp.zeros(OBS_CARDS, dtype), jnp.zeros(OBS_CARDS, dtype),
                  tuple(jnp.zeros((k, k, N_SF, N_SA, 2), dtype) for k in OBS_CARDS))


def add_counts(a: Counts, b: Counts) -> Counts:
    """Elementwise sum of two :class:`Counts`."""
    return jax.tree.map(jnp.add, a, b)


def sufficient_counts(data: Transitions, weights, hv_assign, dtype=None) -> Counts:
    """Weighted counts of ``data`` under the hard imputation ``hv_assign`` (see :class:`Counts`)."""
    dtype = dtype or jnp.asarray(weights).dtype
    x = data.x
    w = jnp.asarray(weights).astype(dtype)
    idx = (x[:, 0], x[:, 1], x[:, 2], x[:, 3])
    total = jnp.zeros(OBS_CARDS, dtype).at[idx].add(w)
    ones = jnp.zeros(OBS_CARDS, dtype).at[idx].add(w * jnp.asarray(hv_assign).astype(dtype))
    child = tuple(_child_counts(data, w, jnp.asarray(hv_assign, jnp.int32), c, dtype) for c in range(4))
    return Counts(total, ones, child)


class EMResult(NamedTuple):
    """Diagnostics of one fit.

    Attributes:
      iterations: int32, E/M iterations after M-step 0 (``fit_gradient``: the Adam steps).
      loglik: float[max_iters + 1] (``fit_gradient``: [steps + 1]); entry t = weighted
        complete-data log-likelihood after iteration t (entry 0: after M-step 0); entries past the
        last iteration repeat the last value. ``fit_gradient``: under the hard assignment
        ``e_step`` of the parameters after step t.
      final_loglik: float, the last entry of ``loglik``.
      marginal_loglik: float, weighted marginal log-likelihood of the final model (HV summed out).
      converged: bool, the last parameter change is <= tol.
      max_change: float, largest absolute parameter change of the last iteration (inf if none ran).
      objective: float[max_iters + 1] (``fit_gradient``: [steps + 1]), the objective that the
        method maximises, per iteration like ``loglik``: hard EM the MAP objective
        ``map_objective`` (non-decreasing), gradient the marginal MAP objective.
      hv_assign: int32[N], the final hard imputation (hard: the one the final M-step used;
        gradient: ``e_step`` of the final parameters); ``em.data = posterior`` keeps its counts.
    """

    iterations: Array
    loglik: Array
    final_loglik: Array
    marginal_loglik: Array
    converged: Array
    max_change: Array
    objective: Array
    hv_assign: Array


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _log(p):
    """``log(max(p, 1e-12))``."""
    return jnp.log(jnp.maximum(p, P_FLOOR))


class Prefix(NamedTuple):
    """Only the first ``chunks * size`` transitions of the data can be valid (``em.data=cumulative``:
    the epochs played so far, ``size = t_max``); the functions that take it read those, one chunk of
    ``size`` at a time, and treat the rest as the invalid (zero-weight) transitions they are.

    The numbers are those of the whole data set: a per-transition quantity is the same elementwise
    computation on fewer rows, a scatter-add of the rest would add zeros, and the sums over
    transitions still run over all N (the unread rows contribute 0, as their weight 0 did).
    """

    chunks: Array  # int32 scalar: chunks that hold valid transitions
    size: int  # static: transitions per chunk


def _slice(tree, start, size):
    return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, start, size), tree)


def _per_transition(fn, data, prefix: Prefix | None, shape_dtype):
    """``fn(rows)`` for every transition ([N, ...]): all at once, or chunk by chunk over ``prefix``
    (zeros beyond it)."""
    if prefix is None:
        return fn(data)
    n = jax.tree.leaves(data)[0].shape[0]
    out = jnp.zeros((n,) + shape_dtype.shape, shape_dtype.dtype)

    def body(i, buf):
        return jax.lax.dynamic_update_slice_in_dim(buf, fn(_slice(data, i * prefix.size, prefix.size)),
                                                   i * prefix.size, 0)

    return jax.lax.fori_loop(0, prefix.chunks, body, out)


def _scatter_add(table, index_fn, rows, values, prefix: Prefix | None):
    """``table.at[index_fn(rows)].add(values)``, rows in order; over ``prefix`` chunk by chunk (the same
    additions in the same order: the rows past it add zeros)."""
    if prefix is None:
        return table.at[index_fn(rows)].add(values)

    def body(i, t):
        start = i * prefix.size
        return t.at[index_fn(_slice(rows, start, prefix.size))].add(_slice(values, start, prefix.size))

    return jax.lax.fori_loop(0, prefix.chunks, body, table)


def _float_dtype(model: DDN):
    return model.hv.dtype


def _pool_unmasked(table, mask):
    """Sum a [5, 11, 2, 2(, ...)] table over the axes k with ``mask[k] = False`` and broadcast back.

    The result depends only on the masked axes: the counts of the joint of the masked parents.
    """
    for k in range(4):
        table = jnp.where(mask[k], table, jnp.sum(table, axis=k, keepdims=True))
    return table


def _replication(mask, dtype):
    """Number of full-joint cells per masked-parent configuration: ``prod_{k unmasked} |X_k|``."""
    cards = jnp.asarray(OBS_CARDS, dtype=dtype)
    return jnp.prod(jnp.where(mask, jnp.ones_like(cards), cards))


def _hv_raw_counts(data: Transitions, weights, hv_assign, dtype, prefix: Prefix | None = None):
    """Weighted counts over the full joint of x_t: ``(total, ones)``, each float[5, 11, 2, 2]."""
    w = weights.astype(dtype)
    idx = lambda x: (x[:, 0], x[:, 1], x[:, 2], x[:, 3])  # noqa: E731
    total = _scatter_add(jnp.zeros(OBS_CARDS, dtype), idx, data.x, w, prefix)
    ones = _scatter_add(jnp.zeros(OBS_CARDS, dtype), idx, data.x, w * hv_assign.astype(dtype), prefix)
    return total, ones


def _hv_cell_counts(data: Transitions, weights, hv_assign, parents, dtype):
    """Weighted counts over the joint of the masked parents, broadcast to [5, 11, 2, 2].

    Returns ``(total, ones)``: ``sum_i w_i 1[pa_i = pa]`` and ``sum_i w_i HV_i 1[pa_i = pa]``.
    """
    x = data.x
    w = weights.astype(dtype)
    idx = (x[:, 0], x[:, 1], x[:, 2], x[:, 3])
    total = jnp.zeros(OBS_CARDS, dtype).at[idx].add(w)
    ones = jnp.zeros(OBS_CARDS, dtype).at[idx].add(w * hv_assign.astype(dtype))
    return _pool_unmasked(total, parents), _pool_unmasked(ones, parents)


def _child_counts(data: Transitions, weights, hv_assign, c: int, dtype, prefix: Prefix | None = None):
    """``n_c[x', x, sf, sa, h] = sum_i w_i 1[x'_{i,c}=x', x_{i,c}=x, a_i=(sf,sa), HV_i=h]``."""
    k = OBS_CARDS[c]

    def idx(rows):
        d, z = rows
        return d.x_next[:, c], d.x[:, c], d.action[:, 0], d.action[:, 1], z

    return _scatter_add(jnp.zeros((k, k, N_SF, N_SA, 2), dtype), idx, (data, hv_assign), weights.astype(dtype),
                        prefix)


#: The flat table of the M-step's counts that depend on the imputation (:func:`_flat_counts`): the
#: HV table's ``ones`` (220 cells), then ``n_c`` of D, HA, BT, TVF, each flattened in C order.
_FLAT_SIZES = (int(np.prod(OBS_CARDS)),) + tuple(k * k * N_SF * N_SA * 2 for k in OBS_CARDS)
_FLAT_OFFSETS = tuple(int(v) for v in np.cumsum((0,) + _FLAT_SIZES))


def flat_index(data: Transitions, prefix: Prefix | None = None) -> Array:
    """int32[5, N]: each row's cell in the flat count table of :func:`_flat_counts`, its HV = 0 cell for the
    children's tables (HV adds 1, the last axis); ``_FLAT_OFFSETS[-1]`` (dropped) past ``prefix``.

    It does not depend on the imputation, so a fit computes it once (issue 21: building the
    six-column scatter indices of every table in every M-step cost more than the scatters)."""
    x, xn, sf, sa = data.x, data.x_next, data.action[:, 0], data.action[:, 1]
    idx = [_FLAT_OFFSETS[0] + ((x[:, 0] * OBS_CARDS[1] + x[:, 1]) * OBS_CARDS[2] + x[:, 2]) * OBS_CARDS[3] + x[:, 3]]
    for c, k in enumerate(OBS_CARDS):
        idx.append(_FLAT_OFFSETS[c + 1] + (((xn[:, c] * k + x[:, c]) * N_SF + sf) * N_SA + sa) * 2)
    idx = jnp.stack(idx).astype(jnp.int32)
    if prefix is not None:
        inside = jnp.arange(idx.shape[1]) < prefix.chunks * prefix.size
        idx = jnp.where(inside[None], idx, _FLAT_OFFSETS[-1])
    return idx


def _flat_counts(index, weights, hv_assign, dtype, prefix: Prefix | None = None, extra: Counts | None = None):
    """``(raw_ones, [n_c])`` of :func:`_hv_raw_counts` and :func:`_child_counts` by one scatter into one
    flat table (:func:`_flat_scatter`): the HV table's ``w * z`` at the state, each child's ``w`` at
    its HV = z cell. Every cell receives the same additions in the same (row) order, so the same
    bits (rows past a prefix are dropped instead of adding their zero weight).

    With ``extra`` the scatter starts from its counts instead of zeros: :func:`m_step` writes
    ``scatter(0) + extra``, which XLA's simplifier turns into ``scatter(extra)`` (the extra counts
    first, then each row's weight), and this reproduces that order explicitly. (With a ``prefix``
    m_step's chunk loop keeps ``scatter(0)`` and adds ``extra`` last; the engine passes a prefix only
    with ``em.data=cumulative``, whose ``extra`` is zero, where the two orders agree.)"""
    w = weights.astype(dtype)
    z = hv_assign.astype(jnp.int32)
    cells = index + jnp.concatenate([jnp.zeros_like(z)[None], jnp.broadcast_to(z, (4,) + z.shape)])
    vals = jnp.concatenate([(w * z.astype(dtype))[None], jnp.broadcast_to(w, (4,) + w.shape)])
    init = None if extra is None else jnp.concatenate([t.reshape(-1) for t in (extra.hv_ones, *extra.child)])
    flat = _flat_scatter(cells, vals, _FLAT_OFFSETS[-1], prefix, init)
    ones = flat[_FLAT_OFFSETS[0]:_FLAT_OFFSETS[1]].reshape(OBS_CARDS)
    counts = [flat[_FLAT_OFFSETS[c + 1]:_FLAT_OFFSETS[c + 2]].reshape((k, k, N_SF, N_SA, 2))
              for c, k in enumerate(OBS_CARDS)]
    return ones, counts


def _flat_total(index, weights, dtype, prefix: Prefix | None = None, extra: Counts | None = None):
    """``raw_total`` of :func:`_hv_raw_counts` (``w`` at the state; the same bits) from :func:`flat_index`
    (with ``extra``: starting from ``extra.hv_total``, as :func:`_flat_counts`)."""
    init = None if extra is None else extra.hv_total.reshape(-1)
    flat = _flat_scatter(index[:1], weights.astype(dtype)[None], _FLAT_SIZES[0], prefix, init)
    return flat.reshape(OBS_CARDS)


def _flat_scatter(cells, vals, table: int, prefix: Prefix | None, init=None):
    """float[table]: ``init.at[cells].add(vals)`` (``init`` float[table], default zeros), cells int32[R, N]
    (``>= table``: dropped), vals float[R, N]; the additions of each cell in row order
    (:func:`_flat_scatter_of`)."""
    n = cells.shape[-1]
    size, chunks = (n, jnp.ones((), jnp.int32)) if prefix is None else (prefix.size, prefix.chunks)
    init = jnp.zeros((table,), vals.dtype) if init is None else init.astype(vals.dtype)
    return _flat_scatter_of(table, size)(cells, vals, chunks, init)


@functools.cache
def _flat_scatter_of(table: int, size: int):
    """The scatter of :func:`_flat_scatter` for a table of ``table`` cells, rows read ``size`` at a time."""

    @jax.custom_batching.custom_vmap
    def scatter(cells, vals, chunks, init):
        return init.at[cells.reshape(-1)].add(vals.reshape(-1), mode="drop", wrap_negative_indices=False)

    @scatter.def_vmap
    def scatter_vmap(axis_size, in_batched, cells, vals, chunks, init):
        """Seeds batched: 1-D scatters into a [seeds * table] table, seed b's cells offset by
        ``b * table``, one chunk of ``size`` rows of every seed at a time (``chunks``: the largest;
        rows past a seed's own prefix are dropped anyway).

        vmap's own rule prepends the seed to every index (an [seeds * R * N, 2] index array built
        in every M-step, which cost more than the scatter); the cells and the order of their
        additions are the same.
        """
        cells, vals, init = (a if b else jnp.broadcast_to(a, (axis_size,) + a.shape)
                             for a, b in zip((cells, vals, init), (*in_batched[:2], in_batched[3]), strict=True))
        chunks = jnp.max(chunks) if in_batched[2] else chunks
        offset = (jnp.arange(axis_size, dtype=jnp.int32) * table)[:, None, None]
        cells = jnp.where(cells < table, cells + offset, axis_size * table)  # dropped rows stay dropped

        def add(i, flat):
            c = jax.lax.dynamic_slice_in_dim(cells, i * size, size, axis=2)
            v = jax.lax.dynamic_slice_in_dim(vals, i * size, size, axis=2)
            return flat.at[c.reshape(-1)].add(v.reshape(-1), mode="drop", wrap_negative_indices=False)

        flat = jax.lax.fori_loop(0, chunks, add, init.reshape(-1))
        return flat.reshape(axis_size, table), True

    return scatter


def _column_weight(data: Transitions, weights, c: int, dtype, prefix: Prefix | None = None):
    """``sum_i w_i 1[x_{i,c} = x, a_i = (sf, sa)]``, float[|X_c|, 5, 11] (any h)."""
    k = OBS_CARDS[c]
    idx = lambda d: (d.x[:, c], d.action[:, 0], d.action[:, 1])  # noqa: E731
    return _scatter_add(jnp.zeros((k, N_SF, N_SA), dtype), idx, data, weights.astype(dtype), prefix)


def _log_tables(model: DDN):
    """Floored log tables: ``(log P(HV=0|.), log P(HV=1|.))`` [5,11,2,2] and log CPTs."""
    return _log(1.0 - model.hv), _log(model.hv), tuple(_log(t) for t in model.cpts)


def _scores_from_logs(log_hv0, log_hv1, log_cpts, children, data: Transitions):
    """``s[i, h] = log P(h | pa_i) + sum_{c child} log T_c[x'_{i,c}, x_{i,c}, a_i, h]``, [N, 2]."""
    x, xn, sf, sa = data.x, data.x_next, data.action[:, 0], data.action[:, 1]
    idx = (x[:, 0], x[:, 1], x[:, 2], x[:, 3])
    s = jnp.stack([log_hv0[idx], log_hv1[idx]], axis=-1)  # (N, 2)
    for c, lt in enumerate(log_cpts):
        col = lt[xn[:, c], x[:, c], sf, sa, :]  # (N, 2)
        s = s + jnp.where(children[c], col, jnp.zeros_like(col))
    return s


def _score_rows(model: DDN, d: Transitions):
    """``s[i, h] = log P(h | pa_i) + sum_{c child} log T_c[x'_{i,c}, x_{i,c}, a_i, h]``, float[n, 2]:
    an elementwise function of row i's (x_i, a_i, x'_i), so equal rows give equal bits."""
    x, xn, sf, sa = d.x, d.x_next, d.action[:, 0], d.action[:, 1]
    p1 = model.hv[x[:, 0], x[:, 1], x[:, 2], x[:, 3]]
    s = jnp.stack([_log(1.0 - p1), _log(p1)], axis=-1)  # (n, 2)
    for c, t in enumerate(model.cpts):
        col = _log(t[xn[:, c], x[:, c], sf, sa, :])  # (n, 2)
        s = s + jnp.where(model.children[c], col, jnp.zeros_like(col))
    return s


def _scores(model: DDN, data: Transitions, prefix: Prefix | None = None):
    """Per-transition log joint of (HV = h, children's outcomes), float[N, 2] (0 past ``prefix``).

    The same numbers as ``_scores_from_logs(*_log_tables(model), ...)``, but the entries are
    gathered before the log, so a call costs O(N) logs instead of one per table entry.
    """
    return _per_transition(lambda d: _score_rows(model, d), data, prefix,
                           jax.ShapeDtypeStruct((2,), model.hv.dtype))


DISTINCT_CHUNK = 64  # distinct transitions scored per step of the loop of :func:`_distinct_scores`


class Rows(NamedTuple):
    """Transitions without their weights: x, x_next int32[M, 4], action int32[M, 2]."""

    x: Array
    x_next: Array
    action: Array


class Distinct(NamedTuple):
    """The distinct transitions ``(x, a, x')`` of a data set (issue 21: the agent repeats itself, so a
    default seed's 1,000 transitions hold about 100 distinct ones).

    Hard EM's E-step is a function of ``(x_i, a_i, x'_i)`` alone under a fixed model, so it is
    computed once per distinct transition and gathered back (:func:`_distinct_scores`): the same
    elementwise operations on the same integers, so the same bits as :func:`_scores`. Its imputation
    is then one value per distinct transition, so the M-steps after the first add each distinct
    transition once with the summed weight of its rows (:func:`distinct_weights`): the same counts,
    up to the order of the float additions (docs/model-choices.md, "Determinism").

    Attributes:
      rows: :class:`Rows` [M] (M = N rounded up to whole ``DISTINCT_CHUNK``), the distinct
        transitions in key order (:func:`_transition_key`), then padding (zeros).
      inverse: int32[N], the index of each transition's distinct transition.
      inside: bool[N], the rows before the :class:`Prefix` (all rows without one).
      chunks: int32 scalar, ``ceil(n_distinct / DISTINCT_CHUNK)`` (the rows to score).
    """

    rows: Rows
    inverse: Array
    inside: Array
    chunks: Array


_N_STATES = OBS_CARDS[0] * OBS_CARDS[1] * OBS_CARDS[2] * OBS_CARDS[3]


def _state_code(x):
    return ((x[:, 0] * OBS_CARDS[1] + x[:, 1]) * OBS_CARDS[2] + x[:, 2]) * OBS_CARDS[3] + x[:, 3]


def _state_of(code):
    tvf = code % OBS_CARDS[3]
    code = code // OBS_CARDS[3]
    bt = code % OBS_CARDS[2]
    code = code // OBS_CARDS[2]
    return jnp.stack([code // OBS_CARDS[1], code % OBS_CARDS[1], bt, tvf], axis=-1)


def _transition_key(d: Transitions) -> Array:
    """int32[N] mixed-radix code ``(x * 55 + a) * 220 + x'`` of ``(x, a, x')`` (< 220 * 55 * 220)."""
    act = d.action[:, 0] * N_SA + d.action[:, 1]
    return ((_state_code(d.x) * (N_SF * N_SA) + act) * _N_STATES + _state_code(d.x_next)).astype(jnp.int32)


def distinct(data: Transitions, prefix: Prefix | None = None) -> Distinct:
    """The :class:`Distinct` transitions of ``data``: one sort of the keys (rows past ``prefix`` get the
    largest int32, so they sort last), a binary search of each row's key, the distinct transitions
    decoded from their keys. x, x_next and action must lie within their cardinalities (the engine's
    buffers do), so that equal keys mean equal rows."""
    key = _transition_key(data)
    n = key.shape[0]
    m = n + (-n % DISTINCT_CHUNK)  # whole chunks
    top = jnp.iinfo(jnp.int32).max
    inside = jnp.ones((n,), bool) if prefix is None else jnp.arange(n) < prefix.chunks * prefix.size
    key = jnp.where(inside, key, top)
    ordered = jnp.sort(key)
    new = jnp.concatenate([jnp.ones((1,), bool), ordered[1:] != ordered[:-1]]) & (ordered < top)
    slot = jnp.where(new, jnp.cumsum(new.astype(jnp.int32)) - 1, m)
    keys = jnp.full((m,), top, jnp.int32).at[slot].set(ordered, mode="drop")  # sorted distinct keys
    inverse = jnp.minimum(jnp.searchsorted(keys, key), m - 1).astype(jnp.int32)
    code = jnp.where(keys < top, keys, 0)
    x_next = _state_of(code % _N_STATES)
    code = code // _N_STATES
    act = code % (N_SF * N_SA)
    action = jnp.stack([act // N_SA, act % N_SA], axis=-1)
    x = _state_of(code // (N_SF * N_SA))
    chunks = (jnp.sum(new.astype(jnp.int32)) + DISTINCT_CHUNK - 1) // DISTINCT_CHUNK
    rows = Rows(x.astype(jnp.int32), x_next.astype(jnp.int32), action.astype(jnp.int32))
    return Distinct(rows, inverse, inside, chunks)


def _distinct_row_scores(model: DDN, dist: Distinct):
    """The scores of each distinct transition of ``dist``, float[M, 2] (0 past its ``chunks``): the rows of
    :func:`_score_rows` of ``dist.rows``."""
    return _per_transition(lambda d: _score_rows(model, d), dist.rows, Prefix(dist.chunks, DISTINCT_CHUNK),
                           jax.ShapeDtypeStruct((2,), model.hv.dtype))


def _rows_of(dist: Distinct, per_distinct, fill):
    """A per-distinct-transition array [M, ...] gathered back to the data set's rows [N, ...] (``fill``
    past the :class:`Prefix`)."""
    inside = dist.inside.reshape(dist.inside.shape + (1,) * (per_distinct.ndim - 1))
    return jnp.where(inside, per_distinct[dist.inverse], jnp.asarray(fill, per_distinct.dtype))


def _distinct_scores(model: DDN, dist: Distinct):
    """:func:`_scores` of the data set of ``dist`` (the same bits), scoring each distinct transition once."""
    return _rows_of(dist, _distinct_row_scores(model, dist), 0)


def distinct_weights(dist: Distinct, weights) -> Array:
    """float[M]: the summed weight of the rows of each distinct transition of ``dist`` (0 for the padding).

    ``W_d = sum_{i: d(i) = d} w_i`` over the rows before the :class:`Prefix`, added in row order.
    A hard imputation is one value per distinct transition after E-step 0, so the M-step's weighted
    counts ``sum_i w_i 1[cell_i = cell]`` (SPEC §5) equal ``sum_d W_d 1[cell_d = cell]``: 1,000 rows
    become about 100-150 additions per table (issue 21), the sums in another order.
    """
    m = dist.rows.x.shape[0]
    w = jnp.where(dist.inside, weights, jnp.zeros((), weights.dtype))
    return jnp.zeros((m,), weights.dtype).at[dist.inverse].add(w, wrap_negative_indices=False)


def _log_prior_from_logs(log_hv0, log_hv1, log_cpts, prior: DDN, parents, children, kappa,
                         update_hv0, hv_kappa=None, extra: Counts | None = None):
    """MAP pseudo-count term of the objective, from log tables (see module docstring).

    ``hv_kappa`` (default ``kappa``) weighs the HV table's uniform prior (0 for ``mle``);
    ``extra`` (``em.data = posterior``) adds ``sum N log theta`` of the previous fits' counts.
    """
    dtype = log_hv1.dtype
    rep = _replication(parents, dtype)
    hv_kappa = kappa if hv_kappa is None else hv_kappa
    # each masked-parent configuration once
    hv_term = jnp.asarray(hv_kappa, dtype) * jnp.sum(0.5 * (log_hv0 + log_hv1)) / rep
    child_term = jnp.zeros((), dtype)
    for c, lt in enumerate(log_cpts):
        p0 = prior.cpts[c][..., 0]
        h1 = jnp.sum(p0 * lt[..., 1])  # sum over (x', x, sf, sa) of T0 log T, h = 1
        h0 = jnp.sum(p0 * lt[..., 0])
        term = h1 + jnp.where(update_hv0, h0, jnp.zeros_like(h0))
        child_term = child_term + jnp.where(children[c], term, jnp.zeros_like(term))
    total = hv_term + jnp.asarray(kappa, dtype) * child_term
    if extra is not None:
        # log tables are constant along unmasked parent axes, so full-joint counts pool exactly.
        total = total + jnp.sum(extra.hv_ones * log_hv1 + (extra.hv_total - extra.hv_ones) * log_hv0)
        for c, lt in enumerate(log_cpts):
            term = jnp.sum(extra.child[c] * lt)
            total = total + jnp.where(children[c], term, jnp.zeros_like(term))
    return total


# --------------------------------------------------------------------------------------------
# Weights, initial imputation, E- and M-steps, likelihoods
# --------------------------------------------------------------------------------------------


def transition_weights(utility, valid, first) -> Array:
    """Utility-difference weights of Algorithm 1 (SPEC §5, paper eq. of w_i).

    ``w_0 = 1``, ``w_i = 1 + |U_{i-1} - U_i|``; ``w_i = 1`` also wherever ``first[i]`` (a new epoch
    starts) or transition i-1 is not valid (no predecessor in the data); ``w_i = 0`` where
    ``valid[i]`` is False.

    Args:
      utility: float[N] realised utilities U_i; valid: bool[N]; first: bool[N].
    Returns:
      float[N].
    """
    u = jnp.asarray(utility)
    u = u.astype(jnp.result_type(u.dtype, float))
    valid = jnp.asarray(valid, bool)
    prev_u = jnp.concatenate([u[:1], u[:-1]])
    prev_valid = jnp.concatenate([jnp.zeros((1,), bool), valid[:-1]])
    w = 1.0 + jnp.abs(prev_u - u)
    restart = jnp.asarray(first, bool) | ~prev_valid  # includes i = 0
    w = jnp.where(restart, jnp.ones_like(w), w)
    return jnp.where(valid, w, jnp.zeros_like(w))


def initial_assignment(key, ip_hv, valid, init: str = "threshold") -> Array:
    """E-step 0 of Algorithm 1: impute HV from the probability of influence (SPEC §5).

    ``init = "threshold"``: ``HV_i = 1[IP_HV_i > 0.5]``; ``"sample"``: ``HV_i ~ Bernoulli(IP_HV_i)``
    with ``key``. Invalid transitions get 0 (their weight is 0 anyway).

    Args:
      key: PRNG key (used by "sample" only); ip_hv: float[N]; valid: bool[N]; init: static str.
    Returns:
      int32[N].
    """
    ip_hv = jnp.asarray(ip_hv)
    if init == "threshold":
        z = ip_hv > 0.5
    elif init == "sample":
        z = jax.random.bernoulli(key, jnp.clip(ip_hv, 0.0, 1.0))
    else:
        raise ValueError(f"em.init must be one of {INITS}, got {init!r}")
    return jnp.where(jnp.asarray(valid, bool), z, False).astype(jnp.int32)


def m_step(prior: DDN, data: Transitions, weights, hv_assign, parents, children, kappa,
           update_hv0=False, extra: Counts | None = None, hv_estimator: str = "map",
           tying: str = "none", tie_l2=1.0, tie_lr=1.0, tie_steps: int = 30, prefix: Prefix | None = None) -> DDN:
    """M-step of Algorithm 1: weighted counts and MAP blend (SPEC §5).

    HV CPT over the joint of the masked parents (unmasked axes summed out, broadcast back to
    [5, 11, 2, 2])::

        theta_HV[pa] = (n[pa, HV=1] + kappa * 0.5) / (n[pa] + kappa),    exactly 0.5 if n[pa] = 0.

    Child c (``children[c]``), every column (x, sf, sa, h), with the prior
    T0_c = prior.cpts[c][..., 0]::

        T_c[:, x, sf, sa, h] = (n_c[:, x, sf, sa, h] + kappa T0_c[:, x, sf, sa])
                               / (sum_{x'} n_c[x', x, sf, sa, h] + kappa),
                               exactly T0_c[:, x, sf, sa] if the column has no weight.

    The h = 0 slice is learned only if ``update_hv0`` (default: kept equal to T0_c); a non-child
    has T0_c in both slices. This blend is the exact maximiser of ``map_objective`` over theta.

    With ``tying`` = ``shared`` | ``hierarchical`` (SPEC §5, :mod:`acslwl_jax.model.em_tying`) the
    children's h = 1 slices are instead :func:`~acslwl_jax.model.em_tying.tied_hv1_columns` of their
    h = 1 counts (``extra`` included): a log-linear offset of T0_c shared by all actions (``shared``,
    fitted by L-BFGS with ``tie_l2``, ``tie_lr``, ``tie_steps``), or the per-action blend toward that
    fit (``hierarchical``); the HV table and the h = 0 slices are as above.

    Args:
      prior: DDN whose h = 0 slices are the CPTs before the HV was added.
      data: Transitions [N]; weights: float[N]; hv_assign: int32[N] in {0, 1}.
      parents, children: bool[4] masks over (D, HA, BT, TVF).
      kappa: float scalar >= 0; update_hv0: bool (Python or traced).
      extra: optional :class:`Counts` added to the counts before the blend (``em.data =
        posterior``: the previous fits' counts as pseudo-counts of the prior).
      hv_estimator: static, ``"map"`` (blend with kappa) | ``"mle"`` (``n_1 / n`` for the HV table).
      tying: static ``"none"`` | ``"shared"`` | ``"hierarchical"`` (``em.tying``); tie_l2, tie_lr:
        float scalars (``em.tie_l2``, ``em.tie_lr``); tie_steps: static int (``em.tie_steps``).
      prefix: optional :class:`Prefix` (the rows that can be valid).
    Returns:
      DDN with the learned hv, cpts and masks ``(parents, children)``.
    """
    dtype = _float_dtype(prior)
    parents = jnp.asarray(parents, bool)
    children = jnp.asarray(children, bool)
    kappa = jnp.asarray(kappa, dtype)
    hv_assign = jnp.asarray(hv_assign, jnp.int32)

    raw_total, raw_ones = _hv_raw_counts(data, weights, hv_assign, dtype, prefix)
    counts = [_child_counts(data, weights, hv_assign, c, dtype, prefix) for c in range(4)]
    return _blend(prior, raw_total, raw_ones, counts, parents, children, kappa, update_hv0, extra, hv_estimator,
                  tying, tie_l2, tie_lr, tie_steps)


def _blend(prior: DDN, raw_total, raw_ones, counts, parents, children, kappa, update_hv0, extra, hv_estimator,
           tying, tie_l2, tie_lr, tie_steps) -> DDN:
    """The MAP blend of :func:`m_step` from its weighted counts: ``raw_total``, ``raw_ones``
    float[5, 11, 2, 2] over the full joint of x_t, ``counts`` the four ``n_c`` (x', x, sf, sa, h)."""
    dtype = _float_dtype(prior)
    if hv_estimator not in HV_ESTIMATORS:
        raise ValueError(f"em.hv_estimator must be one of {HV_ESTIMATORS}, got {hv_estimator!r}")
    if extra is not None:
        raw_total, raw_ones = raw_total + extra.hv_total, raw_ones + extra.hv_ones
    total, ones = _pool_unmasked(raw_total, parents), _pool_unmasked(raw_ones, parents)
    hv_kappa = kappa if hv_estimator == "map" else jnp.zeros_like(kappa)
    has = total > 0
    denom = jnp.where(has, total + hv_kappa, jnp.ones_like(total))
    hv = jnp.where(has, (ones + 0.5 * hv_kappa) / denom, jnp.full_like(total, 0.5))
    if extra is not None:
        counts = [n + extra.child[c] for c, n in enumerate(counts)]
    tied = None
    if tying != "none":
        # em.tying (SPEC §5): the HV = 1 slices from the HV = 1 counts of the children only.
        p0s = tuple(t[..., 0] for t in prior.cpts)
        n1s = tuple(jnp.where(children[c], n[..., 1], jnp.zeros_like(n[..., 1])) for c, n in enumerate(counts))
        tied = em_tying.tied_hv1_columns(p0s, n1s, tying, kappa, tie_l2, tie_lr, tie_steps)
    cpts = []
    update_hv0 = jnp.asarray(update_hv0)
    for c in range(4):
        p0 = prior.cpts[c][..., 0]  # (K, K, 5, 11)
        pri = jnp.stack([p0, p0], axis=-1)  # (K, K, 5, 11, 2)
        h1 = None if tied is None else tied[c].astype(dtype)
        # A non-child keeps the prior; under vmap a table no seed has as a child is not blended.
        cpts.append(where_any(children[c], _child_table, pri, counts[c], pri, kappa, update_hv0, h1))
    return prior._replace(cpts=tuple(cpts), hv=hv, parents=parents, children=children)


def _child_table(n, pri, kappa, update_hv0, h1=None):
    """A child's table after the blend of :func:`m_step`, float[K, K, 5, 11, 2]: every column
    ``(n + kappa T0) / (sum n + kappa)`` (T0 where it has no weight); the h = 0 slice only with
    ``update_hv0`` (else T0), the h = 1 slice ``h1`` if given (the tied columns)."""
    tot = jnp.sum(n, axis=0, keepdims=True)
    col_has = tot > 0
    den = jnp.where(col_has, tot + kappa, jnp.ones_like(tot))
    learned = jnp.where(col_has, (n + kappa * pri) / den, pri)
    h0 = jnp.where(update_hv0, learned[..., 0], pri[..., 0])
    return jnp.stack([h0, learned[..., 1] if h1 is None else h1], axis=-1)


def where_any(pred, fn, otherwise, *args):
    """``jnp.where(pred, fn(*args), otherwise)`` (pred a bool scalar), with ``fn`` skipped under
    ``vmap`` when no element of the batch has ``pred``.

    EM's tables of the variables that are not children of the HV stay the prior, and in most
    seeds HA and TVF are none (the related set is {BT, D} or {BT}): their blend and their change
    (HA alone is 13,310 of the 17,160 CPT entries) need not be computed. Under ``vmap`` a
    ``jax.custom_batching.custom_vmap`` rule computes the batch's ``fn`` only if some seed of the
    batch has ``pred`` (a ``lax.cond`` on ``any(pred)``), so every seed gets the same bits as the
    plain ``where``. ``fn`` must be a module-level function of ``args`` (None allowed) returning an
    array shaped like ``otherwise``.
    """
    return _where_any_of(fn, tuple(a is None for a in args))(pred, otherwise,
                                                             *(a for a in args if a is not None))


@functools.cache
def _where_any_of(fn, absent: tuple):
    """The custom-vmapped :func:`where_any` of ``fn``; ``absent[i]``: argument i is None."""

    def call(arrays):
        it = iter(arrays)
        return fn(*(None if a else next(it) for a in absent))

    @jax.custom_batching.custom_vmap
    def where(pred, otherwise, *arrays):
        return jnp.where(pred, call(arrays), otherwise)

    @where.def_vmap
    def where_vmap(axis_size, in_batched, pred, otherwise, *arrays):
        def plain(p, o, *a):
            return jnp.where(p, call(a), o)

        def compute():
            axes = tuple(0 if b else None for b in in_batched)
            return jax.vmap(plain, in_axes=axes, axis_size=axis_size)(pred, otherwise, *arrays)

        def skip():
            return otherwise if in_batched[1] else jnp.broadcast_to(otherwise, (axis_size,) + otherwise.shape)

        return jax.lax.cond(jnp.any(pred) if in_batched[0] else pred, compute, skip), True

    return where


def where_any_tree(pred, fn, otherwise, inputs):
    """:func:`where_any` for a pytree: ``tree_map(where(pred, ., .), fn(inputs), otherwise)``, with ``fn``
    skipped under ``vmap`` when no element of the batch has ``pred`` (the same bits as the plain ``where``).

    Args:
      pred: bool scalar; fn: ``inputs -> pytree`` shaped like ``otherwise``; otherwise: a pytree of
      arrays; inputs: a pytree of arrays (None allowed), everything ``fn`` reads that may be batched.
    """
    out_leaves, out_def = jax.tree.flatten(otherwise)
    in_leaves, in_def = jax.tree.flatten(inputs)
    n = len(out_leaves)

    def select(p, xs):
        new = jax.tree.leaves(fn(jax.tree.unflatten(in_def, xs[n:])))
        return tuple(jnp.where(p, a, b) for a, b in zip(new, xs[:n], strict=True))

    @jax.custom_batching.custom_vmap
    def where(p, *xs):
        return select(p, xs)

    @where.def_vmap
    def where_vmap(axis_size, in_batched, p, *xs):
        def compute():
            axes = tuple(0 if b else None for b in in_batched)
            return jax.vmap(lambda q, *x: select(q, x), in_axes=axes, axis_size=axis_size)(p, *xs)

        def skip():
            return tuple(x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
                         for x, b in zip(xs[:n], in_batched[1:n + 1], strict=True))

        return jax.lax.cond(jnp.any(p) if in_batched[0] else p, compute, skip), (True,) * n

    return jax.tree.unflatten(out_def, where(pred, *out_leaves, *in_leaves))


def e_step(model: DDN, data: Transitions, prefix: Prefix | None = None) -> Array:
    """E-step t of Algorithm 1 (SPEC §5): the most probable HV of each transition.

    ``HV_i = argmax_h [log P(HV=h | pa_i) + sum_{c child} log T_c[x'_{i,c}, x_{i,c}, a_i, h]]``
    (logs floored at 1e-12; ties -> 0; invalid transitions -> 0).

    Args:
      model: DDN (its ``children`` mask selects the children); data: Transitions [N];
      prefix: optional :class:`Prefix`.
    Returns:
      int32[N].
    """
    return _assign(_scores(model, data, prefix), data)


def _assign(s, data: Transitions) -> Array:
    """The hard imputation of per-transition scores [N, 2]: 1 where ``s[:, 1] > s[:, 0]`` at valid rows."""
    z = (s[:, 1] > s[:, 0]) & jnp.asarray(data.valid, bool)
    return z.astype(jnp.int32)


def complete_loglik(model: DDN, data: Transitions, weights, hv_assign, prefix: Prefix | None = None) -> Array:
    """Weighted complete-data log-likelihood of the hidden-variable part of the model.

    ``sum_i w_i [log P(HV_i | pa_i) + sum_{c child} log T_c[x'_{i,c}, x_{i,c}, a_i, HV_i]]``
    (the factors that do not involve HV are constant and left out; w_i = 0 drops invalid rows).

    Returns:
      float scalar.
    """
    return _picked_sum(_scores(model, data, prefix), weights, hv_assign)


def _picked_sum(s, weights, hv_assign) -> Array:
    """``sum_i w_i s[i, HV_i]`` of per-transition scores [N, 2]."""
    z = jnp.asarray(hv_assign, jnp.int32)
    picked = jnp.take_along_axis(s, z[:, None], axis=1)[:, 0]
    return jnp.sum(weights.astype(s.dtype) * picked)


def marginal_loglik(model: DDN, data: Transitions, weights, prefix: Prefix | None = None) -> Array:
    """Weighted marginal log-likelihood, HV summed out.

    ``sum_i w_i log sum_h P(HV=h | pa_i) prod_{c child} T_c[x'_{i,c}, x_{i,c}, a_i, h]``.

    Returns:
      float scalar.
    """
    s = _scores(model, data, prefix)
    return jnp.sum(weights.astype(s.dtype) * jax.nn.logsumexp(s, axis=1))


def log_prior(model: DDN, prior: DDN, kappa, update_hv0=False) -> Array:
    """MAP pseudo-count term of the hard-EM objective (SPEC §5 blend as a Dirichlet-type prior).

    ``kappa [sum_pa (1/2 log theta_HV[pa] + 1/2 log(1 - theta_HV[pa]))
    + sum_{c child} sum_{free columns (x, a, h)} sum_{x'} T0_c[x', x, a] log T_c[x', x, a, h]]``,
    pa over the configurations of the masked parents (``model.parents``), free columns: h = 1, and
    h = 0 when ``update_hv0``. The M-step blend maximises ``complete_loglik + log_prior``.

    Returns:
      float scalar.
    """
    log_hv0, log_hv1, log_cpts = _log_tables(model)
    return _log_prior_from_logs(log_hv0, log_hv1, log_cpts, prior, model.parents, model.children,
                                kappa, update_hv0)


def map_objective(model: DDN, prior: DDN, data: Transitions, weights, hv_assign, kappa,
                  update_hv0=False) -> Array:
    """The objective J(z, theta) that hard EM ascends: ``complete_loglik + log_prior``.

    Returns:
      float scalar.
    """
    return complete_loglik(model, data, weights, hv_assign) + log_prior(model, prior, kappa,
                                                                         update_hv0)


def max_parameter_change(a: DDN, b: DDN) -> Array:
    """Largest absolute difference over ``hv`` and all CPT entries (the EM stopping criterion)."""
    diffs = [jnp.max(jnp.abs(a.hv - b.hv))]
    diffs += [jnp.max(jnp.abs(ta - tb)) for ta, tb in zip(a.cpts, b.cpts, strict=True)]
    return jnp.max(jnp.stack(diffs))


def _max_abs_diff(a, b):
    return jnp.max(jnp.abs(a - b))


def _change_of_children(a: DDN, b: DDN) -> Array:
    """:func:`max_parameter_change` of two models of one fit (the same prior and children): a
    non-child's table is the prior's in both (a change of exactly 0), so under ``vmap`` the tables
    no seed has as a child are not compared (:func:`where_any`); the same bits."""
    zero = jnp.zeros((), a.hv.dtype)
    diffs = [jnp.max(jnp.abs(a.hv - b.hv))]
    diffs += [where_any(a.children[c], _max_abs_diff, zero, ta, tb)
              for c, (ta, tb) in enumerate(zip(a.cpts, b.cpts, strict=True))]
    return jnp.max(jnp.stack(diffs))


# --------------------------------------------------------------------------------------------
# Hard weighted EM
# --------------------------------------------------------------------------------------------


class _HardCarry(NamedTuple):
    model: DDN
    scores: Array  # float[M, 2]: the scores of ``model`` per distinct transition (its E-step and log-likelihoods)
    hv_assign: Array  # int32[M]: the last imputation per distinct transition (before the loop: 0)
    iterations: Array  # int32
    change: Array  # float
    running: Array  # bool
    loglik: Array  # float[max_iters + 1]
    objective: Array  # float[max_iters + 1]


def _start(key, prior, data, parents, children, kappa, init, update_hv0, extra=None,
           hv_estimator="map", tie: dict | None = None, prefix: Prefix | None = None):
    """Weights, E-step 0 and M-step 0 (shared by both methods; ``tie``: the tying keywords of
    :func:`m_step`)."""
    weights = transition_weights(data.utility, data.valid, data.first).astype(_float_dtype(prior))
    z0 = initial_assignment(key, data.ip_hv, data.valid, init)
    m0 = m_step(prior, data, weights, z0, parents, children, kappa, update_hv0, extra, hv_estimator,
                **(tie or {}), prefix=prefix)
    return weights, z0, m0


def fit_hard(key, prior: DDN, data: Transitions, parents, children, params: EMParams, *,
             init: str = "threshold", max_iters: int = 100, update_hv0=False,
             track_objective: bool = True, extra: Counts | None = None,
             hv_estimator: str = "map", tying: str = "none", tie_steps: int = 30,
             prefix: Prefix | None = None):
    """Hard weighted EM (Algorithm 1, SPEC §5) in one ``lax.while_loop``.

    E-step 0 from IP_HV (``init``), M-step 0; then, while the largest absolute parameter change of
    the last iteration exceeds ``params.tol`` and fewer than ``max_iters`` iterations ran
    (at least one runs if ``max_iters > 0``): E-step under the previous parameters, M-step.
    Under ``vmap`` the loop runs until every seed stopped; a stopped seed's carry is frozen by
    ``jnp.where`` on its own ``running`` flag, so vmapped and per-seed fits agree.

    What no imputation changes is computed once per fit (issue 21): the distinct transitions
    (:func:`distinct`; each E-step scores every distinct ``(x, a, x')`` once, the bits of
    :func:`e_step`), every row's and every distinct transition's cells in one flat table of counts
    (:func:`flat_index`; each M-step is one scatter, :func:`_flat_counts`, then :func:`m_step`'s
    blend) and the summed weight of each distinct transition (:func:`distinct_weights`). M-step 0
    imputes from IP_HV row by row and adds every row (the bits of :func:`m_step`); the later M-steps,
    whose imputation is one value per distinct transition, add each distinct transition once with its
    summed weight: the same counts with the additions in another order, so they and the
    log-likelihoods may differ from :func:`m_step`'s in the last bits (``tests/test_em.py``).

    Args:
      key: PRNG key (``init = "sample"``); prior: DDN (the CPTs before the HV, h = 0 slices);
      data: Transitions [N]; parents, children: bool[4]; params: EMParams (kappa, tol);
      init: "threshold" | "sample" (static); max_iters: static int >= 0;
      update_hv0: learn the h = 0 slices of the children too.
      track_objective: static; also record the MAP objective per iteration (it needs a log of
        every table entry, the costliest part of an iteration). Without it
        ``EMResult.objective`` equals ``loglik`` (the pseudo-count term left out).
      extra: optional :class:`Counts` of previous fits joining the prior (``em.data=posterior``).
      hv_estimator: static ``"map"`` | ``"mle"`` (see the module docstring).
      tying: static ``"none"`` | ``"shared"`` | ``"hierarchical"`` (``em.tying``, SPEC §5): the
        M-step's HV = 1 child columns (:func:`m_step`), with ``params.tie_l2``, ``params.tie_lr``
        and the static ``tie_steps``; the E-step uses the tied CPTs. With tying the objective has
        no pseudo-count form here: ``EMResult.objective`` equals ``loglik``.
      prefix: optional :class:`Prefix`: only the rows before it can be valid (the same result,
        without reading the rest).
    Returns:
      ``(model, EMResult)``; ``EMResult.loglik`` / ``objective`` are float[max_iters + 1].
    """
    def prior_term(model):
        if not track_objective or tying != "none":
            return jnp.zeros((), dtype)
        log_hv0, log_hv1, log_cpts = _log_tables(model)
        return _log_prior_from_logs(log_hv0, log_hv1, log_cpts, prior, model.parents, model.children,
                                    kappa, update_hv0, hv_kappa, extra)

    dtype = _float_dtype(prior)
    kappa = jnp.asarray(params.kappa, dtype)
    hv_kappa = kappa if hv_estimator == "map" else jnp.zeros_like(kappa)
    tol = jnp.asarray(params.tol, dtype)
    tying_args = (tying, 1.0 if params.tie_l2 is None else params.tie_l2,
                  1.0 if params.tie_lr is None else params.tie_lr, tie_steps)
    parents = jnp.asarray(parents, bool)
    children = jnp.asarray(children, bool)
    # What every iteration reads and no imputation changes: the distinct transitions (E-step), the
    # rows' cells in the flat count table and the HV table's totals (M-step).
    dist = distinct(data, prefix)
    index = flat_index(data, prefix)
    weights = transition_weights(data.utility, data.valid, data.first).astype(dtype)
    hv_total = _flat_total(index, weights, dtype, prefix, extra)  # extra's counts start the scatters
    # The M-steps after the first: each distinct transition once, with its rows' summed weight (the
    # HV table's totals too, so that a state whose rows all impute HV = 1 gets ones == total exactly).
    summed = distinct_weights(dist, weights)
    by_distinct = Prefix(dist.chunks, DISTINCT_CHUNK)
    cells = flat_index(dist.rows, by_distinct)
    summed_total = _flat_total(cells, summed, dtype, by_distinct, extra)

    def blend(total, ones, counts):
        return _blend(prior, total, ones, counts, parents, children, kappa, update_hv0, None, hv_estimator,
                      *tying_args)

    def m_step_of(z):
        """:func:`m_step` (the same bits) from the flat counts of the row imputation ``z`` (int32[N])."""
        return blend(hv_total, *_flat_counts(index, weights, z, dtype, prefix, extra))

    def m_step_distinct(z):
        """:func:`m_step` of the imputation ``z`` (int32[M]) of the distinct transitions (the same counts,
        added in another order: :func:`distinct_weights`)."""
        return blend(summed_total, *_flat_counts(cells, summed, z, dtype, by_distinct, extra))

    z0 = initial_assignment(key, data.ip_hv, data.valid, init)  # E-step 0, M-step 0 (as _start), row by row
    m0 = m_step_of(z0)
    # Each model's scores are computed once per distinct transition: its log-likelihood, then the next
    # E-step (and, for the last model, the marginal log-likelihood) read them.
    s0 = _distinct_row_scores(m0, dist)
    ll0 = _picked_sum(_rows_of(dist, s0, 0), weights, z0)
    obj0 = ll0 + prior_term(m0)
    steps = jnp.arange(max_iters + 1)

    carry = _HardCarry(
        model=m0,
        scores=s0,
        hv_assign=jnp.zeros(summed.shape, jnp.int32),
        iterations=jnp.zeros((), jnp.int32),
        change=jnp.full((), jnp.inf, dtype),
        running=jnp.asarray(max_iters > 0),
        loglik=jnp.full((max_iters + 1,), ll0, dtype),
        objective=jnp.full((max_iters + 1,), obj0, dtype),
    )

    def body(c: _HardCarry) -> _HardCarry:
        z = (c.scores[:, 1] > c.scores[:, 0]).astype(jnp.int32)  # e_step(c.model, data), per distinct transition
        model = m_step_distinct(z)
        change = _change_of_children(model, c.model)  # max_parameter_change(model, c.model)
        it = c.iterations + 1
        scores = _distinct_row_scores(model, dist)
        # complete_loglik(model, data, weights, z), row by row (a sum over the distinct transitions would
        # depend on which rows past a Prefix are read: their order, not their zero weights).
        ll = _picked_sum(_rows_of(dist, scores, 0), weights, _rows_of(dist, z, 0))
        obj = ll + prior_term(model)
        new = _HardCarry(
            model=model,
            scores=scores,
            hv_assign=z,
            iterations=it,
            change=change,
            running=(change > tol) & (it < max_iters),
            loglik=jnp.where(steps >= it, ll, c.loglik),
            objective=jnp.where(steps >= it, obj, c.objective),
        )
        # Freeze a seed that has stopped (vmap runs the body until all seeds stop).
        return jax.tree_util.tree_map(lambda a, b: jnp.where(c.running, a, b), new, c)

    out = jax.lax.while_loop(lambda c: c.running, body, carry)
    result = EMResult(
        iterations=out.iterations,
        loglik=out.loglik,
        final_loglik=out.loglik[-1],
        marginal_loglik=jnp.sum(weights * jax.nn.logsumexp(_rows_of(dist, out.scores, 0), axis=1)),  # of out.model
        converged=out.change <= tol,
        max_change=out.change,
        objective=out.objective,
        # The last imputation row by row (E-step 0's if the loop ran no iteration).
        hv_assign=jnp.where(out.iterations > 0, _rows_of(dist, out.hv_assign, 0) * jnp.asarray(data.valid, jnp.int32),
                            z0),
    )
    return out.model, result


# --------------------------------------------------------------------------------------------
# Gradient (soft) counterpart
# --------------------------------------------------------------------------------------------


def fit_gradient(key, prior: DDN, data: Transitions, parents, children, params: EMParams, *,
                 init: str = "threshold", steps: int = 200, learning_rate=0.05,
                 update_hv0=False, extra: Counts | None = None, hv_estimator: str = "map"):
    """Maximise the weighted marginal log-likelihood plus the MAP prior by Adam (soft EM analogue).

    Start: the hard M-step-0 estimate theta_0 (as in ``fit_hard``). Free parameters, as logits
    (softmax over the outcome axis; initialised at ``log max(theta_0, 1e-12)``):

    - the HV CPT: logits over h per cell of [5, 11, 2, 2], averaged along the non-parent axes
      (so P(HV | .) depends on the masked parents only);
    - for each child c: the h = 1 columns, and the h = 0 columns if ``update_hv0``.

    Objective (maximised; ``optax.adam(learning_rate)``, ``steps`` steps in ``lax.scan``)::

        sum_i w_i log sum_h P(h | pa_i) prod_{c child} T_c[x'_{i,c}, x_{i,c}, a_i, h]
        + kappa sum_pa 1/2 (log theta_HV[pa] + log(1 - theta_HV[pa]))
        + kappa sum_{free child columns} sum_{x'} T0_c log T_c.

    Columns without weight keep the fallbacks exactly: HV cells whose masked-parent configuration
    has no weighted data stay 0.5, child columns (x, sf, sa) with no weighted data stay T0_c.

    With ``extra`` (``em.data = posterior``) the previous fits' counts add ``sum N log theta`` to
    the objective and count as data for the fallbacks; ``hv_estimator = "mle"`` drops the HV
    table's pseudo-count term.

    Args:
      as ``fit_hard``; steps: static int >= 1; learning_rate: Adam step size.
    Returns:
      ``(model, EMResult)``: iterations = steps; loglik[t] (t = 0..steps) = complete-data
      log-likelihood of the parameters after step t under their hard assignment ``e_step``;
      objective[t] = the marginal MAP objective; max_change = change of the last step.
    """
    dtype = _float_dtype(prior)
    kappa = jnp.asarray(params.kappa, dtype)
    tol = jnp.asarray(params.tol, dtype)
    parents = jnp.asarray(parents, bool)
    children = jnp.asarray(children, bool)
    hv_kappa = kappa if hv_estimator == "map" else jnp.zeros_like(kappa)
    weights, _, m0 = _start(key, prior, data, parents, children, kappa, init, update_hv0, extra,
                            hv_estimator)

    hv_raw, _ = _hv_raw_counts(data, weights, jnp.zeros_like(data.valid, jnp.int32), dtype)
    col_w = [_column_weight(data, weights, c, dtype) for c in range(4)]  # [K, 5, 11]
    if extra is not None:
        hv_raw = hv_raw + extra.hv_total
        col_w = [w + jnp.sum(extra.child[c], axis=(0, -1)) for c, w in enumerate(col_w)]
    hv_has = _pool_unmasked(hv_raw, parents) > 0  # [5, 11, 2, 2]
    col_has = [w > 0 for w in col_w]
    free = []
    for c in range(4):
        h1 = children[c] & col_has[c]
        h0 = h1 & jnp.asarray(update_hv0, bool)
        free.append(jnp.stack([h0, h1], axis=-1)[None])  # [1, K, 5, 11, 2]
    fixed_logs = tuple(_log(prior.cpts[c][..., 0])[..., None] for c in range(4))
    log_half = jnp.log(jnp.asarray(0.5, dtype))

    def logs_of(theta):
        hv_logits, cpt_logits = theta
        for k in range(4):
            hv_logits = jnp.where(parents[k], hv_logits,
                                  jnp.mean(hv_logits, axis=k, keepdims=True))
        lhv = jax.nn.log_softmax(hv_logits, axis=-1)
        log_hv0 = jnp.where(hv_has, lhv[..., 0], log_half)
        log_hv1 = jnp.where(hv_has, lhv[..., 1], log_half)
        log_cpts = tuple(
            jnp.where(free[c], jax.nn.log_softmax(cpt_logits[c], axis=0), fixed_logs[c])
            for c in range(4)
        )
        return log_hv0, log_hv1, log_cpts

    def model_of(theta) -> DDN:
        log_hv0, log_hv1, log_cpts = logs_of(theta)
        hv = jnp.where(hv_has, jnp.exp(log_hv1), jnp.full_like(log_hv1, 0.5))
        cpts = tuple(
            jnp.where(free[c], jnp.exp(log_cpts[c]),
                      jnp.broadcast_to(prior.cpts[c][..., :1], log_cpts[c].shape))
            for c in range(4)
        )
        return prior._replace(cpts=cpts, hv=hv, parents=parents, children=children)

    def objective(theta):
        log_hv0, log_hv1, log_cpts = logs_of(theta)
        s = _scores_from_logs(log_hv0, log_hv1, log_cpts, children, data)
        marg = jnp.sum(weights * jax.nn.logsumexp(s, axis=1))
        return marg + _log_prior_from_logs(log_hv0, log_hv1, log_cpts, prior, parents, children,
                                           kappa, update_hv0, hv_kappa, extra)

    def loglik_of(theta):
        model = model_of(theta)
        return complete_loglik(model, data, weights, e_step(model, data))

    theta0 = (
        jnp.stack([_log(1.0 - m0.hv), _log(m0.hv)], axis=-1),
        tuple(_log(t) for t in m0.cpts),
    )
    opt = optax.adam(learning_rate)
    value_and_grad = jax.value_and_grad(lambda th: -objective(th))

    def step(carry, _):
        theta, state, _prev = carry
        neg, grad = value_and_grad(theta)
        updates, state = opt.update(grad, state, theta)
        return (optax.apply_updates(theta, updates), state, theta), (-neg, loglik_of(theta))

    init_carry = (theta0, opt.init(theta0), theta0)
    (theta, _, prev), (objs, lls) = jax.lax.scan(step, init_carry, None, length=steps)
    # The scan recorded the values before each step; append those of the final parameters.
    objs = jnp.concatenate([objs, objective(theta)[None]])
    lls = jnp.concatenate([lls, loglik_of(theta)[None]])
    model = model_of(theta)
    change = max_parameter_change(model, model_of(prev))  # of the last Adam step
    result = EMResult(
        iterations=jnp.asarray(steps, jnp.int32),
        loglik=lls,
        final_loglik=lls[-1],
        marginal_loglik=marginal_loglik(model, data, weights),
        converged=change <= tol,
        max_change=change,
        objective=objs,
        hv_assign=e_step(model, data),
    )
    return model, result


def fit(key, prior: DDN, data: Transitions, parents, children, params: EMParams, *,
        method: str = "hard", init: str = "threshold", max_iters: int = 100, update_hv0=False,
        steps: int = 200, learning_rate=0.05, track_objective: bool = True,
        extra: Counts | None = None, hv_estimator: str = "map", tying: str = "none",
        tie_steps: int = 30, prefix: Prefix | None = None):
    """CPT estimation by the static ``method``: "hard" (fit_hard) | "gradient" (fit_gradient).

    ``extra``: previous fits' :class:`Counts` (``em.data = posterior``); ``hv_estimator``:
    ``"map"`` | ``"mle"``; ``tying``, ``tie_steps``: ``em.tying`` (hard EM only, SPEC §5: hard
    weighted EM stays the outer loop of a tied fit); ``prefix``: the rows that can be valid
    (:class:`Prefix`; the gradient method reads every row).

    Returns:
      ``(model, EMResult)``.
    """
    if tying not in TYINGS:
        raise ValueError(f"em.tying must be one of {TYINGS}, got {tying!r}")
    if prior.cpts[0].shape[-1] != 2:
        raise ValueError("em.fit fits a binary HV; a prior with an HV of cardinality "
                         f"{prior.cpts[0].shape[-1]} is fitted by acslwl_jax.model.em_card.fit")
    if method == "hard":
        return fit_hard(key, prior, data, parents, children, params, init=init,
                        max_iters=max_iters, update_hv0=update_hv0,
                        track_objective=track_objective, extra=extra, hv_estimator=hv_estimator,
                        tying=tying, tie_steps=tie_steps, prefix=prefix)
    if method == "gradient" and tying != "none":
        raise ValueError(f"em.tying={tying} needs em.method=hard (hard weighted EM is the outer loop)")
    if method == "gradient":
        return fit_gradient(key, prior, data, parents, children, params, init=init, steps=steps,
                            learning_rate=learning_rate, update_hv0=update_hv0, extra=extra,
                            hv_estimator=hv_estimator)
    raise ValueError(f"em.method must be one of {METHODS}, got {method!r}")


# --------------------------------------------------------------------------------------------
# Convergence between epochs (SPEC §6, experiment.stop)
# --------------------------------------------------------------------------------------------


class Visits(NamedTuple):
    """Unweighted visit counts of one epoch's valid transitions (the columns a fit can move).

    Attributes:
      hv: float[5, 11, 2, 2], transitions per state x_t (the HV table's columns).
      child: 4 arrays float[|X_c|, 5, 11], transitions per child column (x_{t,c}, sf, sa).
    """

    hv: Array
    child: tuple


def visit_counts(data: Transitions, dtype=float, prefix: Prefix | None = None) -> Visits:
    """:class:`Visits` of ``data`` (only ``valid`` transitions count; only the rows before ``prefix``)."""
    w = jnp.asarray(data.valid, dtype)
    hv = _scatter_add(jnp.zeros(OBS_CARDS, dtype), lambda x: (x[:, 0], x[:, 1], x[:, 2], x[:, 3]), data.x, w, prefix)
    return Visits(hv, tuple(_column_weight(data, w, c, dtype, prefix) for c in range(4)))


def hv_distance(new: DDN, old: DDN) -> Array:
    """Total-variation distance of ``P(HV | x)`` between two models per state x, float[5, 11, 2, 2]:
    ``|P_new(HV=1 | x) - P_old(HV=1 | x)|`` for a binary HV; ``1/2 sum_h |P_new(h | x) - P_old(h | x)|``
    for an HV of cardinality K > 2 (``em.hv_card``)."""
    if new.cpts[0].shape[-1] == 2:
        return jnp.abs(new.hv - old.hv)
    gap = jnp.abs(new.hv - old.hv)
    return 0.5 * (jnp.abs(jnp.sum(new.hv, axis=-1) - jnp.sum(old.hv, axis=-1)) + jnp.sum(gap, axis=-1))


def visited_tv(new: DDN, old: DDN, visits_prev: Visits, visits_now: Visits, either: bool = False) -> Array:
    """Visit-weighted mean total-variation distance between two fits (``experiment.stop``, SPEC §6).

    ``either=False`` (``experiment.stop=visited_tv``): over the columns visited in **both** epochs
    (``visits_prev > 0`` and ``visits_now > 0``), each weighted by its visits in the epoch just played
    (``visits_now``). ``either=True`` (the TV part of ``experiment.stop=stable``): over the columns
    visited in **either** epoch (``visits_prev > 0`` or ``visits_now > 0``), each weighted by its visits
    in the two epochs together (``visits_prev + visits_now``), so a column tried for the first time in
    this epoch, which moves from the prior to its data, counts. Distances::

        HV table, state x:        tv_x = |P_new(HV=1 | x) - P_old(HV=1 | x)|   (K > 2: :func:`hv_distance`)
        child c (new.children), column (x_c, sf, sa):
                                  tv = max_h 1/2 sum_{x'} |T_c,new[x', x_c, a, h] - T_c,old[x', x_c, a, h]|
        metric = sum_columns w tv / sum_columns w        (1.0, the largest TV, when no column qualifies)

    Args:
      new, old: the DDNs after and before this epoch's fit; visits_prev, visits_now: :class:`Visits`
        of the previous epoch and of the epoch just played.
      either: static; which columns count (see above).
    Returns:
      float scalar in [0, 1].
    """
    dtype = new.hv.dtype

    def weight(prev, now):
        if either:
            return jnp.where((prev > 0) | (now > 0), prev + now, 0.0).astype(dtype)
        return jnp.where((prev > 0) & (now > 0), now, 0.0).astype(dtype)

    w = weight(visits_prev.hv, visits_now.hv)
    num = jnp.sum(w * hv_distance(new, old))
    den = jnp.sum(w)
    for c in range(4):
        tv = 0.5 * jnp.sum(jnp.abs(new.cpts[c] - old.cpts[c]), axis=0)  # [K, 5, 11, 2]
        tv = jnp.max(tv, axis=-1)
        wc = jnp.where(new.children[c], weight(visits_prev.child[c], visits_now.child[c]), 0.0).astype(dtype)
        num = num + jnp.sum(wc * tv)
        den = den + jnp.sum(wc)
    return jnp.where(den > 0, num / jnp.maximum(den, 1e-30), jnp.ones((), dtype))
