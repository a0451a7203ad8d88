"""Surprise statistics: entropy, information dispersion, surprise divergence and the tests on them.

Paper §4.2-4.3 and §5.1 (SPEC §3). For a discrete distribution ``P = (p_1..p_k)`` (natural logs):

* entropy ``H(P) = -sum_j p_j log p_j`` (eq:entropy);
* information dispersion ``V_I(P) = sum_j p_j (log p_j)^2 - H(P)^2`` (eq:information dispersion);
* surprise divergence ``D_S(Q||P) = (H(Q,P) - H(P)) / sqrt(V_I(P))`` (eq:Surprise Divergence);
* surprise coefficient ``C_S(x_i||P) = |-log p_i - H(P)| / sqrt(V_I(P))``
  (eq:surprise_coefficient);
* utility surprise ``C_U = sign * C_S(u||P_U)`` (eq:Utility_surprise);
* probability of influence of the hidden variable ``IP_HV`` (eq:probability_influence_HV);
* observation surprise test: statistic, p-value, critical value (eq:hypothesis test).

Conventions. Every probability input is an array whose LAST axis is the distribution (``(..., k)``);
leading axes are batch axes and broadcast between ``q`` and ``p``. All functions are pure, jit-able,
vmap-able and dtype-agnostic (the result has the input's floating dtype; floors are cast to it).
Inputs are assumed normalised along the last axis.

Numerical policy (SPEC §3, [resolved]):

* probabilities are clipped to ``[p_floor, 1]`` before any log (``p_floor`` default 1e-12, raised to
  the dtype's smallest normal number if that is larger, e.g. for float16);
* ``0 log 0 = 0``: entropy-like sums are weighted by the *unclipped* probabilities, so a zero entry
  contributes exactly 0;
* ``V_I`` is floored at ``v_floor`` (default 1e-12) before the square root;
* a surprise numerator ``|-log p_i - H(P)| < 1e-9`` gives a coefficient (and signed information) of
  exactly 0.

Implementation note. ``-log p_i - H(P)`` and ``V_I`` are evaluated on logs centred at the log of the
largest probability, ``c_j = log p_j - max_l log p_l`` (exact rewrites for a normalised P):
``-log p_i - H(P) = sum_j p_j c_j - c_i`` and ``V_I(P) = sum_j p_j (c_j - sum_l p_l c_l)^2``. For a
distribution that is uniform over its support every ``c_j`` on the support is exactly 0, so the
numerator and ``V_I`` are exactly 0 (the naive float32 forms leave rounding residues of ~1e-6 that
the 1/sqrt(v_floor) factor would blow up to O(1) spurious surprise), and the centred second moment
is non-negative by construction (no ``E[X^2] - E[X]^2`` cancellation).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import erf, erfc, ndtri

__all__ = [
    "SurpriseParams",
    "ordered_sum",
    "safe_log",
    "entropy",
    "information_dispersion",
    "cross_entropy",
    "kl_divergence",
    "surprise_divergence",
    "signed_information",
    "surprise_coefficient",
    "utility_surprise",
    "chi1_cdf",
    "influence_probability",
    "z_critical",
    "p_value",
    "reject",
    "pooled_statistic",
]

# Below this the surprise numerator |-log p_i - H| is treated as exactly 0 (SPEC §3).
NUMERATOR_TOL = 1e-9


class SurpriseParams(NamedTuple):
    """Numeric surprise parameters, carried as data (a pytree; vmappable for sweeps).

    Fields are scalars (or arrays with a leading sweep axis under vmap).
    """

    p_floor: float = 1e-12  # `surprise.p_floor`: probabilities clipped to [p_floor, 1] before log
    v_floor: float = 1e-12  # `surprise.v_floor`: V_I floored at this before sqrt
    alpha: float = 0.05  # `surprise.alpha`: two-sided significance level of the observation test


# ----------------------------------------------------------------------------------- helpers


def _as_float(x) -> jax.Array:
    """Array of x, cast to the default float dtype if it is not already floating."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _at_least_f32(fn, x: jax.Array) -> jax.Array:
    """fn(x) evaluated in at least float32 (jax's ndtri rejects f16/bf16), cast back to x.dtype."""
    return fn(x.astype(jnp.promote_types(x.dtype, jnp.float32))).astype(x.dtype)


def _floor(value, dtype) -> jax.Array:
    """A floor cast to `dtype`, never below the dtype's smallest normal number (never 0)."""
    return jnp.maximum(jnp.asarray(value, dtype=dtype), jnp.finfo(dtype).tiny)


def _centred_log(p: jax.Array, p_floor) -> jax.Array:
    """c_j = log p_j - max_l log p_l (clipped logs); shift is gradient-stopped.  (..., k)"""
    lp = safe_log(p, p_floor)
    return lp - jax.lax.stop_gradient(jnp.max(lp, axis=-1, keepdims=True))


def ordered_sum(x: jax.Array) -> jax.Array:
    """``sum_j x[..., j]`` added left to right, ``((x_0 + x_1) + x_2) + ...``: (..., k) -> (...).

    Written as k - 1 elementwise additions, so it rounds alike whatever the leading shape: XLA:CPU
    reduces the last axis in another order for some shapes (e.g. a table of all 220 states at
    once), while an elementwise addition rounds the same in any batch. For the small distributions
    of a step it is what ``jnp.sum`` computes there (the step's own sums are left to right).
    """
    acc = x[..., 0]
    for j in range(1, x.shape[-1]):
        acc = acc + x[..., j]
    return acc


def _centred_moments(p: jax.Array, p_floor) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Centred logs c (..., k), their P-mean cbar (...) and V_I = Var_P[c] (...)."""
    c = _centred_log(p, p_floor)
    cbar = ordered_sum(p * c)
    v = jnp.maximum(ordered_sum(p * jnp.square(c - cbar[..., None])), 0.0)
    return c, cbar, v


def _inv_sd(v: jax.Array, v_floor) -> jax.Array:
    """1 / sqrt(max(V_I, v_floor))."""
    return jax.lax.rsqrt(jnp.maximum(v, _floor(v_floor, v.dtype)))


def _gather_last(x: jax.Array, i) -> jax.Array:
    """x[..., i] with i a scalar or an int array of x's leading shape; out-of-range i is clipped."""
    i = jnp.broadcast_to(jnp.asarray(i, dtype=jnp.int32), x.shape[:-1])
    return jnp.take_along_axis(x, i[..., None], axis=-1, mode="clip")[..., 0]


# ----------------------------------------------------------------------------- information


def safe_log(p, p_floor=1e-12) -> jax.Array:
    """Guarded natural log, ``log(clip(p, p_floor, 1))``; the only log used in this module.

    Args:
      p: probabilities, any shape ``(...)``.
      p_floor: lower clip (SPEC `surprise.p_floor`); raised to the dtype's smallest normal
        number if smaller.

    Returns:
      ``(...)`` finite logs in ``[log p_floor, 0]``.
    """
    p = _as_float(p)
    return jnp.log(jnp.clip(p, _floor(p_floor, p.dtype), 1.0))


def entropy(p, p_floor=1e-12) -> jax.Array:
    """Shannon entropy (eq:entropy): ``H(P) = E_P[-log P(X)] = -sum_j p_j log p_j``.

    ``0 log 0 = 0``: the log is clipped but the weight is the unclipped ``p_j``.

    Args:
      p: ``(..., k)`` distribution on the last axis.
      p_floor: probability floor before the log.

    Returns:
      ``(...)`` entropy in nats.
    """
    p = _as_float(p)
    return -jnp.sum(p * safe_log(p, p_floor), axis=-1)


def information_dispersion(p, p_floor=1e-12) -> jax.Array:
    """Information dispersion (eq:information dispersion), the variance of the information:

    ``V_I(P) = E_P[(-log P(X) - H(P))^2] = sum_j p_j (log p_j)^2 - H(P)^2``.

    Evaluated in the centred two-pass form (see the module docstring), which is non-negative by
    construction and exactly 0 for a distribution uniform over its support. Not floored here
    (``v_floor`` is applied by the functions that divide by ``sqrt(V_I)``).

    Args:
      p: ``(..., k)`` distribution on the last axis.
      p_floor: probability floor before the log.

    Returns:
      ``(...)`` dispersion, ``>= 0``.
    """
    p = _as_float(p)
    return _centred_moments(p, p_floor)[2]


def cross_entropy(q, p, p_floor=1e-12) -> jax.Array:
    """Cross-entropy (eq:div_KL): ``H(Q,P) = -sum_j q_j log p_j``.

    Args:
      q: ``(..., k)`` distribution (the weights; unclipped).
      p: ``(..., k)`` reference distribution (clipped before the log). Leading axes broadcast.
      p_floor: probability floor before the log.

    Returns:
      ``(...)`` cross-entropy in nats.
    """
    q, p = _as_float(q), _as_float(p)
    return -jnp.sum(q * safe_log(p, p_floor), axis=-1)


def kl_divergence(q, p, p_floor=1e-12) -> jax.Array:
    """Kullback-Leibler divergence (eq:div_KL).

    ``D_KL(Q||P) = sum_j q_j log(q_j / p_j) = H(Q,P) - H(Q)``.

    Computed as ``sum_j q_j (log q_j - log p_j)`` with clipped logs (so ``0 log 0 = 0``), and
    clipped at ``>= 0`` against rounding.

    Args:
      q: ``(..., k)`` distribution.
      p: ``(..., k)`` reference distribution. Leading axes broadcast.
      p_floor: probability floor before the logs.

    Returns:
      ``(...)`` divergence in nats, ``>= 0``.
    """
    q, p = _as_float(q), _as_float(p)
    kl = jnp.sum(q * (safe_log(q, p_floor) - safe_log(p, p_floor)), axis=-1)
    return jnp.maximum(kl, 0.0)


# -------------------------------------------------------------------------------- surprise


def surprise_divergence(q, p, p_floor=1e-12, v_floor=1e-12) -> jax.Array:
    """Surprise divergence (eq:Surprise Divergence), asymmetric, reference ``P``:

    ``D_S(Q||P) = E_Q[(-log P(X) - H(P)) / sqrt(V_I(P))] = (H(Q,P) - H(P)) / sqrt(V_I(P))``
    ``          = (D_KL(Q||P) + H(Q) - H(P)) / sqrt(V_I(P))``              (eq:reformulation),

    with ``V_I(P)`` floored at ``v_floor``. ``D_S(P||P) = 0`` exactly (and ``D_S(Q||P) = 0``
    exactly when P is uniform over a support containing Q's). Theorem (§4.2): for ``P_hat`` the
    MLE from n iid draws of P, ``sqrt(n) D_S(P_hat||P) -> N(0, 1)``.

    Args:
      q: ``(..., k)`` compared distribution (e.g. an empirical one).
      p: ``(..., k)`` reference distribution. Leading axes broadcast.
      p_floor: probability floor before the log.
      v_floor: floor on ``V_I(P)`` before the square root.

    Returns:
      ``(...)`` signed divergence (in units of information standard deviations).
    """
    q, p = _as_float(q), _as_float(p)
    c, cbar, v = _centred_moments(p, p_floor)
    # H(Q,P) - H(P) = sum_j p_j c_j - sum_j q_j c_j for normalised Q and P.
    num = cbar - jnp.sum(q * c, axis=-1)
    return num * _inv_sd(v, v_floor)


def signed_information(p, i, p_floor=1e-12, v_floor=1e-12) -> jax.Array:
    """Signed standardised information of outcome ``i`` (eq:surprise_coefficient without the |.|).

    ``s_i = (-log p_i - H(P)) / sqrt(max(V_I(P), v_floor))``, and ``s_i = 0`` exactly when
    ``|-log p_i - H(P)| < 1e-9`` (uniform P, or degenerate P observed at its sure outcome).
    Equals ``D_S(e_i||P)`` for the degenerate ``e_i``. Under ``X ~ P`` (P not uniform on its
    support) ``s_X`` has mean 0 and variance 1, the basis of the pooled test.

    Args:
      p: ``(..., k)`` predictive distribution.
      i: observed outcome index: an int scalar or an int array of shape ``(...)`` (p's leading
        shape). Out-of-range indices are clipped to ``[0, k-1]``; negative ones count from the end.
      p_floor: probability floor before the log.
      v_floor: floor on ``V_I(P)`` before the square root.

    Returns:
      ``(...)`` signed information; large positive for an improbable outcome.
    """
    p = _as_float(p)
    c, cbar, v = _centred_moments(p, p_floor)
    # -log p_i - H(P) = sum_j p_j c_j - c_i for normalised P.
    num = cbar - _gather_last(c, i)
    num = jnp.where(jnp.abs(num) < NUMERATOR_TOL, jnp.zeros_like(num), num)
    return num * _inv_sd(v, v_floor)


def surprise_coefficient(p, i, p_floor=1e-12, v_floor=1e-12) -> jax.Array:
    """Surprise coefficient (eq:surprise_coefficient).

    ``C_S(x_i||P) = |-log p_i - H(P)| / sqrt(V_I(P)) = |signed_information(p, i)| = |D_S(e_i||P)|``;
    ``V_I`` floored at ``v_floor``; exactly 0 when the numerator is below 1e-9. It is also the
    statistic of the observation surprise test (eq:hypothesis test; SPEC §3 divides by
    ``sqrt(V_I)``, not by ``V_I`` as displayed in the paper).

    Args:
      p: ``(..., k)`` predictive distribution.
      i: observed outcome index, int scalar or int array of shape ``(...)``.
      p_floor: probability floor before the log.
      v_floor: floor on ``V_I(P)`` before the square root.

    Returns:
      ``(...)`` coefficient, ``>= 0``.
    """
    return jnp.abs(signed_information(p, i, p_floor, v_floor))


def utility_surprise(p_u, i, u, meu, p_floor=1e-12, v_floor=1e-12) -> jax.Array:
    """Utility surprise (eq:Utility_surprise): ``C_U = sign * C_S(U(x_{t+1}) || P_U)``.

    ``sign = +1`` if ``u >= meu`` else ``-1`` ([resolved]: ``u == MEU`` counts as ``+1``).

    Args:
      p_u: ``(..., k_u)`` utility distribution (predictive joint grouped by utility value).
      i: ``()`` or ``(...)`` int index of the observed utility value in ``p_u``.
      u: ``()`` or ``(...)`` observed utility ``U(x_{t+1})``.
      meu: ``()`` or ``(...)`` maximum expected utility ``MEU(t)``.
      p_floor: probability floor before the log.
      v_floor: floor on ``V_I(P_U)`` before the square root.

    Returns:
      ``(...)`` signed utility surprise; negative when the utility fell short of the MEU.
    """
    c_s = surprise_coefficient(p_u, i, p_floor, v_floor)
    return jnp.where(jnp.asarray(u) >= jnp.asarray(meu), c_s, -c_s)


# ------------------------------------------------------------------------- tests and p-values


def chi1_cdf(x) -> jax.Array:
    """CDF of the chi distribution with one degree of freedom (law of ``|Z|``, ``Z ~ N(0, 1)``):

    ``F(x) = erf(x / sqrt 2)`` for ``x >= 0`` and ``0`` for ``x < 0``.

    Args:
      x: any shape ``(...)``.

    Returns:
      ``(...)`` in ``[0, 1]``.
    """
    x = _as_float(x)
    return jnp.where(x >= 0, erf(jnp.maximum(x, 0.0) / jnp.sqrt(2.0).astype(x.dtype)), 0.0)


def influence_probability(c_u) -> jax.Array:
    """Probability of influence of the hidden variable (eq:probability_influence_HV):

    ``IP_HV = P(HV=1 | C_U) = 1 - P(HV=0 | C_U)`` with
    ``P(HV=0 | C_U) = 1/2 - 1/2 F(|C_U|)`` if ``C_U < 0`` else ``1/2 + 1/2 F(C_U)``, F = chi_1 CDF.

    Since ``F(|c|) = erf(|c|/sqrt 2)`` and erf is odd, both branches equal
    ``IP_HV = 1/2 erfc(C_U / sqrt 2) = Phi(-C_U)``, which is how it is evaluated (no cancellation in
    the tails). ``IP_HV(0) = 1/2``, decreasing in ``C_U``, ``IP_HV(-z_{1-a/2}) = 1 - a/2``.

    Args:
      c_u: utility surprise, any shape ``(...)``.

    Returns:
      ``(...)`` probability in ``[0, 1]``.
    """
    c_u = _as_float(c_u)
    return jnp.clip(0.5 * erfc(c_u / jnp.sqrt(2.0).astype(c_u.dtype)), 0.0, 1.0)


def z_critical(alpha) -> jax.Array:
    """Two-sided critical value of the observation test (eq:hypothesis test): ``z_{1-alpha/2}``.

    Evaluated as ``-Phi^{-1}(alpha/2)`` (accurate for small alpha); ``alpha/2`` is clipped to
    ``[tiny, 1/2]`` so the result is finite and ``>= 0``.

    Args:
      alpha: significance level, any shape ``(...)``.

    Returns:
      ``(...)`` critical value (1.959964 for alpha = 0.05).
    """
    alpha = _as_float(alpha)
    half = jnp.clip(alpha / 2, jnp.finfo(alpha.dtype).tiny, 0.5)
    return jnp.maximum(-_at_least_f32(ndtri, half), 0.0)


def p_value(c_s) -> jax.Array:
    """Two-sided p-value of the observation test (eq:hypothesis test): ``2 (1 - Phi(C_S))``.

    Evaluated as ``2 Phi(-|C_S|) = erfc(|C_S| / sqrt 2)`` (never negative, no cancellation in the
    tail), capped at 1.

    Args:
      c_s: surprise coefficient (or signed statistic), any shape ``(...)``.

    Returns:
      ``(...)`` p-value in ``[0, 1]``.
    """
    c_s = _as_float(c_s)
    return jnp.clip(erfc(jnp.abs(c_s) / jnp.sqrt(2.0).astype(c_s.dtype)), 0.0, 1.0)


def reject(c_s, alpha) -> jax.Array:
    """Critical region of the observation test (eq:hypothesis test): ``C_S >= z_{1-alpha/2}``.

    Args:
      c_s: surprise coefficient, any shape; broadcasts with ``alpha``.
      alpha: significance level (e.g. ``SurpriseParams.alpha``).

    Returns:
      bool array, True where H0 (no surprise) is rejected.
    """
    c_s = _as_float(c_s)
    return c_s >= z_critical(jnp.asarray(alpha, dtype=c_s.dtype))


def pooled_statistic(s, mask) -> jax.Array:
    """Pooled surprise statistic over flagged steps (SPEC §3 "Pooled test"; Lindeberg CLT):

    ``Z = sum_t mask_t s_t / sqrt(max(n, 1))``, ``n = sum_t mask_t``, over the last axis; 0 when
    ``n = 0``. With ``s_t`` the signed information of step t's outcome under its own predictive
    ``P_t``, each term has mean 0 and variance 1 under H0, so ``Z ~ N(0, 1)`` approximately; it is
    ``sqrt(n) D_S(P_hat||P)`` when all ``P_t`` are equal.

    Args:
      s: ``(..., n_steps)`` signed information per step.
      mask: ``(..., n_steps)`` bool (or 0/1) flags of the steps to pool. Broadcasts with ``s``.

    Returns:
      ``(...)`` pooled statistic.
    """
    s = _as_float(s)
    m = jnp.asarray(mask).astype(bool)
    total = jnp.sum(jnp.where(m, s, jnp.zeros_like(s)), axis=-1)
    n = jnp.sum(m, axis=-1).astype(s.dtype)
    return total * jax.lax.rsqrt(jnp.maximum(n, 1.0))
