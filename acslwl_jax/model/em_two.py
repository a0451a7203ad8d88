"""Hard weighted EM for two binary hidden variables (``em.max_hidden = 2``, issue 24, beyond the paper).

The paper's "work in progress" allows several latent variables: "two latent variables will be distinct
if they do not completely coincide in the observed variables with surprises". With
``em.max_hidden = 2`` a second binary HV2 with its own XM structure (parents = children = R2) joins
the first (R1) when a later epoch's latent events relate a set R2 != R1 (:mod:`acslwl_jax.engine.epoch`).
The two HVs are independent given x_t and live in the joint layout of :data:`acslwl_jax.model.ddn.TWO_HV_CARD`
(``j = h1 + 2 h2``), which every inference function reads as an HV of four values.

SPEC is silent on how to fit two HVs; the choices (docs/model-choices.md, "Two hidden variables"):

1. **HV1 first.** HV1 is fitted exactly as with one HV (:func:`acslwl_jax.model.em.fit`, SPEC §5, the
   same key), giving its model and its final imputation ``z1``. While HV2 is absent this *is* the fit
   (:func:`embed`), so ``em.max_hidden = 2`` plays the bits of ``em.max_hidden = 1`` until a second HV
   is added (tested).
2. **E-step 0 of HV2: what HV1 does not explain.** IP_HV_i says only that *some* influence acted at
   transition i. HV2 starts with the influenced transitions HV1's fit leaves at 0:
   ``z2_i = 1[IP_HV_i > 0.5 and z1_i = 0]`` (``init = sample``: ``Bernoulli(IP_HV_i)`` on the rows
   with ``z1_i = 0``, key ``fold_in(key, 2)``). The variant ``em.hv2_init = influenced`` starts HV2 on
   every influenced transition (``z2_i = 1[IP_HV_i > 0.5]``), so that the joint fit, not HV1's, splits
   them.
3. **Factored M-step** (:func:`m_step`) on the joint imputation ``j = z1 + 2 z2``: each HV's table
   from its own marginal counts over its own parents, with SPEC §5's MAP blend
   (``P(h = 1 | pa) = (n_1 + kappa / 2) / (n + kappa)``, 1/2 where ``n = 0``; ``mle``: ``n_1 / n``), and
   ``P(j | x) = P(h1 | x) P(h2 | x)`` (:func:`acslwl_jax.model.ddn.two_hv_joint`). A child c of both
   HVs gets one column per joint value; a child of one HV only is pooled over the other HV's values
   (its slices then repeat: ``T[..., j] = T1[..., j mod 2]`` or ``T2[..., j // 2]``); each view's all-off
   slice stays the prior unless ``update_hv0``, and every column blends with the prior as in SPEC §5.
4. **E-step t:** ``j_i = argmax_j P(j | pa_i) prod_{c child} T_c[x'_{i,c}, x_{i,c}, a_i, j]``
   (:func:`acslwl_jax.model.em_card.scores`, ties to the lowest j), then the loop of
   :func:`acslwl_jax.model.em_card.hard_em` (stop at ``tol`` or ``max_iters``).

Scope as :mod:`acslwl_jax.model.em_card`: ``em.method = hard``, ``em.tying = none``,
``em.data = epoch | cumulative``, a binary ``em.hv_card``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import em as em_lib
from acslwl_jax.model import em_card
from acslwl_jax.model.ddn import DDN
from acslwl_jax.model.em import EMParams, Transitions
from acslwl_jax.types import Array

K = ddn_lib.TWO_HV_CARD  # joint slots: j = h1 + 2 h2


def binary_slots(model: DDN) -> DDN:
    """The one-HV (binary) view of a joint-layout model without HV2: slices j = 0, 1 and ``P(h1 = 1 | x)``."""
    return model._replace(cpts=tuple(t[..., :2] for t in model.cpts), hv=ddn_lib.two_hv_marginals(model.hv)[0])


def embed(binary: DDN) -> DDN:
    """A one-HV model in the joint layout with HV2 absent: ``T[..., j] = T[..., j mod 2]``, ``P(h2 = 1) = 0``.

    Args:
      binary: a DDN with a binary HV (``hv`` float[..., 5, 11, 2, 2]).
    Returns:
      the DDN with K = 4 slots (``hv`` float[..., 5, 11, 2, 2, 3] = ``[P1, 0, 0]``).
    """
    cpts = tuple(jnp.concatenate([t, t], axis=-1) for t in binary.cpts)
    return binary._replace(cpts=cpts, hv=ddn_lib.two_hv_joint(binary.hv, jnp.zeros_like(binary.hv)))


def _hv_table(n0, n1, mask, kappa, hv_estimator: str):
    """``P(h = 1 | pa)`` of one binary HV from its marginal counts over the full joint of x_t (SPEC §5)."""
    n0, n1 = em_lib._pool_unmasked(n0, mask), em_lib._pool_unmasked(n1, mask)
    total = n0 + n1
    k = kappa if hv_estimator == "map" else jnp.zeros_like(kappa)
    has = total > 0
    return jnp.where(has, (n1 + k / 2.0) / jnp.where(has, total + k, 1.0), jnp.full_like(total, 0.5))


def m_step(prior: DDN, data: Transitions, weights, z, r1, r2, kappa, update_hv0=False,
           hv_estimator: str = "map") -> DDN:
    """The factored M-step of two binary HVs (module docstring, item 3).

    Args:
      prior: DDN in the joint layout without HV (h slices equal: T0); data: Transitions [N];
      weights: float[N]; z: int32[N], the joint imputation ``j = h1 + 2 h2``; r1, r2: bool[4], the
      HVs' parents = children (R2 all False: HV2 absent, ``P(h2 = 1) = 0``); kappa: float;
      update_hv0: bool; hv_estimator: static ``"map"`` | ``"mle"``.
    Returns:
      the fitted DDN in the joint layout; its masks are ``r1 | r2``.
    """
    if hv_estimator not in em_lib.HV_ESTIMATORS:
        raise ValueError(f"em.hv_estimator must be one of {em_lib.HV_ESTIMATORS}, got {hv_estimator!r}")
    dtype = prior.cpts[0].dtype
    kappa = jnp.asarray(kappa, dtype)
    r1, r2 = jnp.asarray(r1, bool), jnp.asarray(r2, bool)
    n = em_card.counts(data, weights, z, K, dtype)
    h = n.hv  # [5, 11, 2, 2, 4]
    p1 = _hv_table(h[..., 0] + h[..., 2], h[..., 1] + h[..., 3], r1, kappa, hv_estimator)
    p2 = _hv_table(h[..., 0] + h[..., 1], h[..., 2] + h[..., 3], r2, kappa, hv_estimator)
    p2 = jnp.where(jnp.any(r2), p2, jnp.zeros_like(p2))
    cpts = []
    for c in range(4):
        t0 = prior.cpts[c][..., :1]  # [n, n, 5, 11, 1]
        nc = n.child[c]  # [n, n, 5, 11, 4]
        joint = _learned(nc, t0, kappa, update_hv0)
        by_h1 = _learned(jnp.stack([nc[..., 0] + nc[..., 2], nc[..., 1] + nc[..., 3]], -1), t0, kappa, update_hv0)
        by_h2 = _learned(jnp.stack([nc[..., 0] + nc[..., 1], nc[..., 2] + nc[..., 3]], -1), t0, kappa, update_hv0)
        only1 = jnp.concatenate([by_h1, by_h1], axis=-1)  # j -> h1 = j mod 2
        only2 = jnp.repeat(by_h2, 2, axis=-1)  # j -> h2 = j // 2
        none = jnp.repeat(t0, K, axis=-1)
        table = jnp.where(r1[c] & r2[c], joint, jnp.where(r1[c], only1, jnp.where(r2[c], only2, none)))
        cpts.append(table)
    return prior._replace(cpts=tuple(cpts), hv=ddn_lib.two_hv_joint(p1, p2), parents=r1 | r2, children=r1 | r2)


def _learned(n, t0, kappa, update_hv0):
    """``(n + kappa T0) / (n_col + kappa)`` per slice of ``n`` [..., m] (``T0`` where a column is empty);
    slice 0 is ``T0`` unless ``update_hv0`` (SPEC §5)."""
    col = jnp.sum(n, axis=0, keepdims=True)
    has = col > 0
    learned = jnp.where(has, (n + kappa * t0) / jnp.where(has, col + kappa, 1.0), t0)
    h0 = jnp.where(jnp.asarray(update_hv0), learned[..., :1], t0)
    return jnp.concatenate([h0, learned[..., 1:]], axis=-1)


HV2_INITS = ("residual", "influenced")  # em.hv2_init


def initial_hv2(key, data: Transitions, z1, init: str = "threshold", start: str = "residual") -> Array:
    """E-step 0 of HV2 (module docstring, item 2): int32[N] in {0, 1}.

    ``start`` (``em.hv2_init``): ``residual`` (default), the influenced rows HV1's fit leaves at 0;
    ``influenced``, every influenced row, whatever HV1's imputation (both HVs start on them and the
    joint fit splits them)."""
    if start not in HV2_INITS:
        raise ValueError(f"em.hv2_init must be one of {HV2_INITS}, got {start!r}")
    if init == "threshold":
        on = data.ip_hv > 0.5
    elif init == "sample":
        on = jax.random.bernoulli(jax.random.fold_in(key, 2), jnp.clip(data.ip_hv, 0.0, 1.0))
    else:
        raise ValueError(f"em.init must be one of {em_lib.INITS}, got {init!r}")
    free = (z1 == 0) if start == "residual" else jnp.ones_like(on)
    return (on & free & jnp.asarray(data.valid, bool)).astype(jnp.int32)


def fit(key, prior: DDN, data: Transitions, r1, r2, hv2_on, params: EMParams, *, init: str = "threshold",
        max_iters: int = 100, update_hv0=False, hv_estimator: str = "map", prefix=None,
        hv2_init: str = "residual"):
    """Two-HV EM (module docstring): HV1 by :func:`acslwl_jax.model.em.fit`, then, where ``hv2_on``, the
    joint fit of both HVs from (HV1's imputation, :func:`initial_hv2`).

    Args:
      key: PRNG key; prior: DDN in the joint layout without HV (``ddn.with_hv_card(prior, 4)``);
      data: Transitions [N]; r1, r2: bool[4]; hv2_on: bool (traced); params: EMParams;
      init, max_iters, hv_estimator: static; update_hv0: bool; prefix: :class:`~acslwl_jax.model.em.Prefix`;
      hv2_init: static, ``em.hv2_init`` (:func:`initial_hv2`).
    Returns:
      ``(model, EMResult)``: the joint-layout model, and ``hv_assign`` the joint imputation j.
    """
    one, res1 = em_lib.fit(key, binary_slots(prior), data, r1, r1, params, method="hard", init=init,
                           max_iters=max_iters, update_hv0=update_hv0, track_objective=False,
                           hv_estimator=hv_estimator, prefix=prefix)

    def joint(inputs):
        key, prior, data, r1, r2, params, z1 = inputs
        weights = em_lib.transition_weights(data.utility, data.valid, data.first).astype(prior.cpts[0].dtype)
        z0 = z1 + 2 * initial_hv2(key, data, z1, init, hv2_init)

        def m_step_of(z):
            return m_step(prior, data, weights, z, r1, r2, params.kappa, update_hv0, hv_estimator)

        return em_card.hard_em(m_step_of, z0, data, weights, params.tol, max_iters)

    # The joint fit only where HV2 is on; under vmap skipped when no seed of the batch has it.
    return em_lib.where_any_tree(jnp.asarray(hv2_on, bool), joint, (embed(one), res1),
                                 (key, prior, data, jnp.asarray(r1, bool), jnp.asarray(r2, bool), params,
                                  res1.hv_assign))


def fit_check(method: str, tying: str, extra) -> None:
    """Refuse what this module does not build (validation refuses it first, with the config's words)."""
    if method != "hard" or tying != "none" or extra is not None:
        raise ValueError("em.max_hidden = 2 supports em.method=hard, em.tying=none and em.data=epoch|cumulative "
                         f"(got method={method}, tying={tying}, posterior counts={extra is not None})")


__all__ = ["HV2_INITS", "K", "binary_slots", "embed", "fit", "fit_check", "initial_hv2", "m_step"]
