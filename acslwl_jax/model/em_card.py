"""Hard weighted EM for a hidden variable of cardinality K > 2 (``em.hv_card``, issue 24, beyond the paper).

The paper's HV is binary and :mod:`acslwl_jax.model.em` is Algorithm 1 for it, specialised and
profiled (issue 21). The paper's future work asks for "latent variables of higher cardinality"; this
module is Algorithm 1 with K values, written plainly (one scatter per table, every row scored), for
``em.tying = none``, ``em.method = hard`` and ``em.data = epoch | cumulative``. The model layout is
:mod:`acslwl_jax.model.ddn`'s for K > 2: ``cpts[c][x', x, sf, sa, h]`` with h in 0..K-1 and
``hv[x, k - 1] = P(HV = k | pa(HV) = x)`` for k = 1..K-1.

SPEC §5 fixes everything for K = 2; for K > 2 it is silent, and the choices are (docs/model-choices.md,
"An HV of cardinality 3"):

1. weights: SPEC §5's ``w_i`` (:func:`acslwl_jax.model.em.transition_weights`);
2. E-step 0 (:func:`initial_assignment`): IP_HV = P(HV != 0 | C_U) is the only evidence about HV
   before a fit, and it says nothing about *which* non-zero value, so the non-zero values are
   graded by it: ``HV_i = 0`` if ``IP_HV_i <= 0.5``, else ``1 + #{j = 1..K-2 : IP_HV_i > 0.5 + j / (2 (K - 1))}``
   (K = 3: 1 on (0.5, 0.75], 2 above). ``init = sample``: ``HV_i != 0 ~ Bernoulli(IP_HV_i)``, the
   non-zero value uniform on 1..K-1. With K = 2 both are SPEC §5's rules;
3. M-step (:func:`m_step`): weighted counts and the MAP blend of SPEC §5 with the uniform prior
   over K values for the HV table::

       theta_HV[pa, h] = (n_HV[pa, h] + kappa / K) / (n_HV[pa] + kappa),   1 / K if n_HV[pa] = 0
       T_c[:, x, a, h] = (n_c[:, x, a, h] + kappa T0_c[:, x, a]) / (n_c[., x, a, h] + kappa),
                         T0_c[:, x, a] if n_c[., x, a, h] = 0,

   (``hv_estimator = mle``: ``n_HV[pa, h] / n_HV[pa]``); the h = 0 slice stays T0_c unless
   ``update_hv0``; a non-child keeps T0 in every slice. K = 2 gives SPEC §5's formulas;
4. E-step t (:func:`e_step`): ``HV_i = argmax_h P(h | pa_i) prod_{c child} T_c[x'_{i,c}, x_{i,c}, a_i, h]``
   (ties to the lowest h; invalid rows 0);
5. stop when the largest parameter change is <= ``tol`` or after ``max_iters`` iterations
   (one ``lax.while_loop``, vmap-able over seeds like :func:`acslwl_jax.model.em.fit_hard`).

Hard EM is coordinate ascent on the weighted complete-data log-likelihood plus the pseudo-count
prior, as for K = 2; ``EMResult.objective`` here records the complete-data log-likelihood
(``loglik``) only. ``tests/test_em_card.py`` checks the M-step against a NumPy count on a hand-made
data set and the fit against :mod:`acslwl_jax.model.em` on K = 2 data.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import em as em_lib
from acslwl_jax.model.ddn import DDN
from acslwl_jax.model.em import EMParams, EMResult, Transitions
from acslwl_jax.types import Array
from acslwl_jax.vocab import N_SA, N_SF, OBS_CARDS


def initial_assignment(key, ip_hv, valid, k: int, init: str = "threshold") -> Array:
    """E-step 0 for an HV of cardinality ``k`` (module docstring, item 2): int32[N] in 0..k-1.

    Args:
      key: PRNG key ("sample" only); ip_hv: float[N]; valid: bool[N]; k: static int >= 2;
      init: static ``"threshold"`` | ``"sample"``.
    """
    ip_hv = jnp.asarray(ip_hv)
    if init == "threshold":
        grade = sum((ip_hv > 0.5 + j / (2.0 * (k - 1))).astype(jnp.int32) for j in range(1, k - 1))
        z = jnp.where(ip_hv > 0.5, 1 + grade, 0)
    elif init == "sample":
        key_on, key_value = jax.random.split(key)
        on = jax.random.bernoulli(key_on, jnp.clip(ip_hv, 0.0, 1.0))
        z = jnp.where(on, jax.random.randint(key_value, ip_hv.shape, 1, k), 0)
    else:
        raise ValueError(f"em.init must be one of {em_lib.INITS}, got {init!r}")
    return jnp.where(jnp.asarray(valid, bool), z, 0).astype(jnp.int32)


class CardCounts(NamedTuple):
    """Weighted counts of a data set under a K-valued imputation.

    Attributes:
      hv: float[5, 11, 2, 2, K], ``sum_i w_i 1[x_i = x, HV_i = h]`` over the full joint of x_t.
      child: 4 arrays float[|X_c|, |X_c|, 5, 11, K], ``n_c[x', x, sf, sa, h]``.
    """

    hv: Array
    child: tuple


def counts(data: Transitions, weights, hv_assign, k: int, dtype) -> CardCounts:
    """:class:`CardCounts` of ``data`` (rows of weight 0 add nothing)."""
    x, xn, a = data.x, data.x_next, data.action
    w = jnp.asarray(weights).astype(dtype)
    z = jnp.asarray(hv_assign, jnp.int32)
    hv = jnp.zeros(OBS_CARDS + (k,), dtype).at[x[:, 0], x[:, 1], x[:, 2], x[:, 3], z].add(w)
    child = tuple(
        jnp.zeros((n, n, N_SF, N_SA, k), dtype).at[xn[:, c], x[:, c], a[:, 0], a[:, 1], z].add(w)
        for c, n in enumerate(OBS_CARDS))
    return CardCounts(hv, child)


def m_step(prior: DDN, data: Transitions, weights, hv_assign, parents, children, kappa,
           update_hv0=False, hv_estimator: str = "map") -> DDN:
    """M-step for an HV of cardinality K = ``ddn.hv_card(prior)`` (module docstring, item 3).

    Args:
      prior: DDN with K-valued slots and no HV (its h = 0 slices are T0); data: Transitions [N];
      weights: float[N]; hv_assign: int32[N] in 0..K-1; parents, children: bool[4];
      kappa: float scalar; update_hv0: bool; hv_estimator: static ``"map"`` | ``"mle"``.
    Returns:
      the fitted DDN (``hv`` float[5, 11, 2, 2, K - 1]).
    """
    if hv_estimator not in em_lib.HV_ESTIMATORS:
        raise ValueError(f"em.hv_estimator must be one of {em_lib.HV_ESTIMATORS}, got {hv_estimator!r}")
    k = ddn_lib.hv_card(prior)
    dtype = prior.cpts[0].dtype
    kappa = jnp.asarray(kappa, dtype)
    parents, children = jnp.asarray(parents, bool), jnp.asarray(children, bool)
    n = counts(data, weights, hv_assign, k, dtype)
    n_hv = em_lib._pool_unmasked(n.hv, parents)  # [5, 11, 2, 2, K] over the masked parents' joint
    total = jnp.sum(n_hv, axis=-1, keepdims=True)
    hv_kappa = kappa if hv_estimator == "map" else jnp.zeros_like(kappa)
    has = total > 0
    theta = jnp.where(has, (n_hv + hv_kappa / k) / jnp.where(has, total + hv_kappa, 1.0),
                      jnp.full_like(n_hv, 1.0 / k))
    cpts = []
    for c in range(4):
        t0 = jnp.repeat(prior.cpts[c][..., :1], k, axis=-1)  # [n, n, 5, 11, K]
        col = jnp.sum(n.child[c], axis=0, keepdims=True)
        col_has = col > 0
        learned = jnp.where(col_has, (n.child[c] + kappa * t0) / jnp.where(col_has, col + kappa, 1.0), t0)
        h0 = jnp.where(jnp.asarray(update_hv0), learned[..., :1], t0[..., :1])
        table = jnp.concatenate([h0, learned[..., 1:]], axis=-1)
        cpts.append(jnp.where(children[c], table, t0))
    return prior._replace(cpts=tuple(cpts), hv=theta[..., 1:], parents=parents, children=children)


def scores(model: DDN, data: Transitions) -> Array:
    """``s[i, h] = log P(HV = h | pa_i) + sum_{c child} log T_c[x'_{i,c}, x_{i,c}, a_i, h]``, float[N, K]
    (logs floored at 1e-12, SPEC §3)."""
    x, xn, a = data.x, data.x_next, data.action
    k = ddn_lib.hv_card(model)
    ph = model.hv[x[:, 0], x[:, 1], x[:, 2], x[:, 3]]  # [N, K - 1]
    s = em_lib._log(jnp.stack(ddn_lib.hv_weights(ph, k), axis=-1))
    for c, t in enumerate(model.cpts):
        col = em_lib._log(t[xn[:, c], x[:, c], a[:, 0], a[:, 1], :])  # [N, K]
        s = s + jnp.where(model.children[c], col, jnp.zeros_like(col))
    return s


def e_step(model: DDN, data: Transitions) -> Array:
    """E-step t (module docstring, item 4): int32[N], the most probable HV value of each valid row."""
    return _assign(scores(model, data), data)


def _assign(s, data: Transitions) -> Array:
    return jnp.where(jnp.asarray(data.valid, bool), jnp.argmax(s, axis=-1), 0).astype(jnp.int32)


class _Carry(NamedTuple):
    model: DDN
    scores: Array  # float[N, K]
    hv_assign: Array  # int32[N]
    iterations: Array
    change: Array
    running: Array
    loglik: Array  # float[max_iters + 1]


def fit_hard(key, prior: DDN, data: Transitions, parents, children, params: EMParams, *,
             init: str = "threshold", max_iters: int = 100, update_hv0=False,
             hv_estimator: str = "map"):
    """Hard weighted EM with a K-valued HV (module docstring), K = ``ddn.hv_card(prior)`` > 2.

    Args:
      key: PRNG key (``init = "sample"``); prior: DDN with K-valued slots (``ddn.with_hv_card``);
      data: Transitions [N]; parents, children: bool[4]; params: EMParams (kappa, tol);
      init, max_iters, hv_estimator: static; update_hv0: bool.
    Returns:
      ``(model, EMResult)`` as :func:`acslwl_jax.model.em.fit_hard` (``objective`` = ``loglik``).
    """
    k = ddn_lib.hv_card(prior)
    weights = em_lib.transition_weights(data.utility, data.valid, data.first).astype(prior.cpts[0].dtype)

    def m_step_of(z):
        return m_step(prior, data, weights, z, parents, children, params.kappa, update_hv0, hv_estimator)

    z0 = initial_assignment(key, data.ip_hv, data.valid, k, init)
    return hard_em(m_step_of, z0, data, weights, params.tol, max_iters)


def hard_em(m_step_of, z0, data: Transitions, weights, tol, max_iters: int):
    """The loop of hard EM over K imputed values (module docstring, items 3-5), from the imputation ``z0``.

    Args:
      m_step_of: ``z -> DDN``, the M-step of an imputation int32[N] (the model's E-step is :func:`scores`);
      z0: int32[N], E-step 0; data: Transitions [N]; weights: float[N]; tol: float; max_iters: static int.
    Returns:
      ``(model, EMResult)`` (``objective`` = ``loglik``, the weighted complete-data log-likelihood).
    """
    dtype = weights.dtype
    tol = jnp.asarray(tol, dtype)

    def picked(s, z):
        return jnp.sum(weights * jnp.take_along_axis(s, z[:, None], axis=1)[:, 0])

    m0 = m_step_of(z0)
    s0 = scores(m0, data)
    steps = jnp.arange(max_iters + 1)
    carry = _Carry(m0, s0, z0, jnp.zeros((), jnp.int32), jnp.full((), jnp.inf, dtype),
                   jnp.asarray(max_iters > 0), jnp.full((max_iters + 1,), picked(s0, z0), dtype))

    def body(c: _Carry) -> _Carry:
        z = _assign(c.scores, data)
        model = m_step_of(z)
        change = em_lib.max_parameter_change(model, c.model)
        it = c.iterations + 1
        s = scores(model, data)
        new = _Carry(model, s, z, it, change, (change > tol) & (it < max_iters),
                     jnp.where(steps >= it, picked(s, z), c.loglik))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(c.running, a, b), new, c)

    out = jax.lax.while_loop(lambda c: c.running, body, carry)
    return out.model, EMResult(
        iterations=out.iterations, loglik=out.loglik, final_loglik=out.loglik[-1],
        marginal_loglik=jnp.sum(weights * jax.nn.logsumexp(out.scores, axis=1)),
        converged=out.change <= tol, max_change=out.change, objective=out.loglik, hv_assign=out.hv_assign)


def fit(key, prior: DDN, data: Transitions, parents, children, params: EMParams, *,
        method: str = "hard", tying: str = "none", extra=None, **kwargs):
    """:func:`fit_hard` behind the signature of :func:`acslwl_jax.model.em.fit` (the engine calls either
    by the prior's K). Only what this module builds is accepted: ``method = hard``, ``tying = none``,
    no ``extra`` (``em.data = posterior``); ``prefix`` is ignored (every row is read; rows past it have
    weight 0, so the numbers are the same)."""
    if method != "hard" or tying != "none" or extra is not None:
        raise ValueError("em.hv_card > 2 supports em.method=hard, em.tying=none and em.data=epoch|cumulative "
                         f"(got method={method}, tying={tying}, posterior counts={extra is not None})")
    keep = {n: kwargs[n] for n in ("init", "max_iters", "update_hv0", "hv_estimator") if n in kwargs}
    return fit_hard(key, prior, data, parents, children, params, **keep)


__all__ = ["CardCounts", "counts", "e_step", "fit", "fit_hard", "hard_em", "initial_assignment", "m_step",
           "scores"]
