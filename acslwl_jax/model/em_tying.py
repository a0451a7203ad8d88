"""Learning that generalises across actions: tied HV = 1 columns of the M-step (SPEC §5, ``em.tying``).

In the paper (``em.tying = none``) every HV child X keeps one HV = 1 column per joint action a (55 of
them), so what is learned with one action says nothing about the others. The tied M-steps below
replace those columns; the HV table, the h = 0 slices and the outer loop (hard weighted EM,
Algorithm 1, :mod:`acslwl_jax.model.em`) are unchanged, and the E-step uses the tied CPTs.

``shared``: the HV's effect on child X is one log-linear offset shared by all actions::

    P1_X[x', x, a] = P(X'=x' | X=x, a, HV=1) = P0_X[x', x, a] exp(theta_X[x', x]) / Z_X[x, a],
    Z_X[x, a]      = sum_{x'} P0_X[x', x, a] exp(theta_X[x', x]),

with P0_X the CPT before the HV was added (the prior's h = 0 slice). theta (one [|X|, |X|] table per
child) maximises the weighted complete-data log-likelihood of the HV = 1 transitions minus an L2
penalty (``em.tie_l2`` = lambda)::

    J(theta) = sum_X [ sum_{x', x, a} n1_X[x', x, a] (theta_X[x', x] - log Z_X[x, a]) ]
               - lambda / 2 sum_X ||theta_X||^2,

where ``n1_X[x', x, a]`` are the M-step's weighted counts of the HV = 1 transitions (``em.Counts``
layout without the h axis; with ``em.data = posterior`` the previous fits' counts included). The
constant ``sum n1 log P0`` is left out. J is strictly concave (log Z is a log-sum-exp of affine
functions of theta, lambda > 0), so its maximiser is unique. Counts at cells the prior calls
impossible (P0 = 0) are left out: no offset can give them mass (a multiplicative offset keeps
zeros), so they carry no information about theta (docs/model-choices.md). theta is found by
L-BFGS (``optax.lbfgs``) on ``-J / max(sum n1, 1)`` (the same maximiser, better scaled),
``em.tie_steps`` iterations from theta = 0 (so the M-step is a pure function of the counts), with
``em.tie_lr`` the step size along the L-BFGS direction (1 = the quasi-Newton step).

``hierarchical``: per-action columns as in the paper, but the MAP blend pulls each column toward the
shared fit instead of the prior::

    T_X[:, x, a, 1] = (n1_X[:, x, a] + kappa P1_X[:, x, a]) / (n1_X[., x, a] + kappa),
                      P1_X[:, x, a] where the column has no weight,

so untried actions inherit what tried ones taught and tried ones keep their own data (kappa -> 0:
the per-action MLE where there are data).

Every function is jit- and vmap-able (the mode and the step count are static); dtype follows the
counts. Shapes: ``p0`` / ``n1`` are 4-tuples over the children (D, HA, BT, TVF) of arrays
``[|X|, |X|, 5, 11]`` (x', x, sf, sa); theta a 4-tuple of ``[|X|, |X|]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from acslwl_jax.types import Array

TYINGS = ("none", "shared", "hierarchical")
#: L-BFGS memory (pairs of differences); theta has at most 154 entries, so 10 is plenty.
LBFGS_MEMORY = 10


class SharedFit(NamedTuple):
    """The ``shared`` offsets of one fit and how well L-BFGS converged.

    Attributes:
      theta: 4 arrays float[|X|, |X|], theta_X[x', x].
      grad_norm: float, Euclidean norm of the gradient of the scaled objective ``J / max(sum n1, 1)``
        at ``theta`` (0 at the exact maximiser).
      objective: float, J(theta) (unscaled).
    """

    theta: tuple
    grad_norm: Array
    objective: Array


K_MAX = 11  # the largest cardinality (HA); the children's tables are padded to it and stacked


def _stack(tables, fill=0.0) -> Array:
    """4 arrays [|X|, |X|, ...] padded with ``fill`` to [11, 11, ...] and stacked: [4, 11, 11, ...]."""
    out = []
    for t in tables:
        k = t.shape[0]
        pad = [(0, K_MAX - k), (0, K_MAX - k)] + [(0, 0)] * (t.ndim - 2)
        out.append(jnp.pad(t, pad, constant_values=fill))
    return jnp.stack(out)


def _unstack(stacked, like) -> tuple:
    """Inverse of :func:`_stack`: the leading [|X|, |X|] block of each of the 4 children."""
    return tuple(stacked[i, : t.shape[0], : t.shape[1]] for i, t in enumerate(like))


def _stacked_inputs(p0s, n1s):
    """Stacked prior columns and counts [4, 11, 11, 5, 11]: counts only at cells the prior allows
    (``P0 > 0``; the others carry no information about theta), and the padded columns x >= |X| of
    the prior set to 1 at x' = 0 (no count ever falls there, so they add nothing to J; the 1 keeps
    their log Z finite)."""
    p0 = _stack(p0s)
    n1 = jnp.where(p0 > 0, _stack(n1s), 0.0)
    cards = jnp.asarray([t.shape[0] for t in p0s])
    pad_col = jnp.arange(K_MAX)[None, :] >= cards[:, None]  # [4, 11] over x
    first = (jnp.arange(K_MAX) == 0)[None, :, None]  # x' = 0
    p0 = jnp.where((pad_col[:, None, :] & first)[..., None, None], jnp.ones_like(p0), p0)
    return p0, n1


def _objective_stacked(theta, p0, n1, l2) -> Array:
    """J on stacked arrays: theta [4, 11, 11], p0 and n1 [4, 11, 11, 5, 11].

    ``Z[x, a] = exp(m_x) sum_{x'} P0[x', x, a] exp(theta[x', x] - m_x)`` with ``m_x = max_{x'} theta[x', x]``:
    the exponentials do not depend on the action, so a call takes 484 of them, not 26,620.
    """
    m = jnp.max(theta, axis=1, keepdims=True)  # [4, 1, 11]
    e = jnp.exp(theta - m)  # [4, 11, 11]
    z = jnp.sum(p0 * e[..., None, None], axis=1)  # [4, 11, 5, 11]
    log_z = jnp.log(z) + m[:, 0, :, None, None]
    col = jnp.sum(n1, axis=1)
    return jnp.sum(n1 * theta[..., None, None]) - jnp.sum(col * log_z) - 0.5 * l2 * jnp.sum(theta * theta)


def shared_objective(theta, p0s, n1s, l2) -> Array:
    """``J(theta)`` of the module docstring (the concave objective ``shared`` maximises).

    Args:
      theta: 4 arrays [|X|, |X|]; p0s, n1s: 4 arrays [|X|, |X|, 5, 11]; l2: float scalar > 0.
    Returns:
      float scalar.
    """
    p0, n1 = _stacked_inputs(p0s, n1s)
    return _objective_stacked(_stack(theta), p0, n1, jnp.asarray(l2, n1.dtype))


def shared_columns(p0s, theta) -> tuple:
    """``P1_X[x', x, a] = P0_X exp(theta_X[x', x]) / Z_X[x, a]``: 4 arrays [|X|, |X|, 5, 11].

    Every column sums to 1 and keeps the prior's zeros; theta = 0 gives the prior exactly.
    """
    out = []
    for p0, th in zip(p0s, theta, strict=True):
        # exp(theta - max over x') keeps the products finite; the max cancels in the ratio.
        e = jnp.exp(th - jnp.max(th, axis=0, keepdims=True))[:, :, None, None] * p0
        out.append(e / jnp.sum(e, axis=0, keepdims=True))
    return tuple(out)


def fit_shared(p0s, n1s, l2, lr=1.0, steps: int = 30) -> SharedFit:
    """Maximise :func:`shared_objective` over theta by L-BFGS (``optax.lbfgs``), from theta = 0.

    ``steps`` (static) L-BFGS iterations in a ``lax.scan`` on ``f = -J / max(sum n1, 1)``, each
    moving by ``lr`` times the L-BFGS direction (1 = the quasi-Newton step; the first direction is
    the gradient scaled to length <= 1). There is no line search: f is smooth and strictly convex
    with curvature at most about 1/2 + lambda / sum n1 after the scaling, where these steps converge
    (measured on real data: ``benchmarks/learning.py``), and a line search's inner loop costs
    several times more under ``vmap``. As a safeguard the iterate with the smallest finite gradient
    norm seen is returned (theta = 0, the prior, if every step made it worse): near the maximiser
    the gradient norm is resolved far better in float32 than f itself. The four
    children are fitted as one problem on tables padded to 11 x 11 (J separates over children and
    over the columns x of theta, so this is the same maximiser; padded entries stay 0).

    Args:
      p0s, n1s: 4-tuples of [|X|, |X|, 5, 11] (prior columns, HV = 1 counts); l2: float > 0;
      lr: float > 0; steps: static int >= 1.
    Returns:
      a :class:`SharedFit`.
    """
    dtype = n1s[0].dtype
    l2 = jnp.asarray(l2, dtype)
    p0, n1 = _stacked_inputs(p0s, n1s)
    scale = 1.0 / jnp.maximum(jnp.sum(n1), 1.0)

    def f(theta):
        return -scale * _objective_stacked(theta, p0, n1, l2)

    theta0 = jnp.zeros(p0.shape[:3], dtype)
    opt = optax.lbfgs(learning_rate=jnp.asarray(lr, dtype), memory_size=LBFGS_MEMORY, linesearch=None)
    grad_f = jax.grad(f)

    def sq_norm(g):
        return jnp.sum(g * g)

    def step(carry, _):
        theta, state, best, best_g = carry
        grad = grad_f(theta)
        g2 = sq_norm(grad)
        better = jnp.isfinite(g2) & (g2 < best_g)
        best, best_g = jnp.where(better, theta, best), jnp.where(better, g2, best_g)
        updates, state = opt.update(grad, state, theta)
        return (optax.apply_updates(theta, updates), state, best, best_g), None

    carry = (theta0, opt.init(theta0), theta0, jnp.asarray(jnp.inf, dtype))
    (theta, _, best, best_g), _ = jax.lax.scan(step, carry, None, length=steps)
    grad = grad_f(theta)  # the final iterate, not yet compared
    last_g = sq_norm(grad)
    take_last = jnp.isfinite(last_g) & (last_g < best_g)
    theta = jnp.where(take_last, theta, best)
    grad_norm = jnp.sqrt(jnp.where(take_last, last_g, best_g))
    return SharedFit(_unstack(theta, p0s), grad_norm, _objective_stacked(theta, p0, n1, l2))


def hierarchical_columns(n1s, shared, kappa) -> tuple:
    """Per-action HV = 1 columns blended toward the shared fit (module docstring).

    Args:
      n1s: 4 arrays [|X|, |X|, 5, 11], the HV = 1 counts (all cells, impossible ones included);
      shared: 4 arrays [|X|, |X|, 5, 11], :func:`shared_columns`; kappa: float scalar >= 0.
    Returns:
      4 arrays [|X|, |X|, 5, 11], column-stochastic.
    """
    out = []
    for n1, p1 in zip(n1s, shared, strict=True):
        tot = jnp.sum(n1, axis=0, keepdims=True)
        has = tot > 0
        den = jnp.where(has, tot + kappa, jnp.ones_like(tot))
        out.append(jnp.where(has, (n1 + kappa * p1) / den, p1))
    return tuple(out)


def tied_hv1_columns(p0s, n1s, tying: str, kappa, l2, lr=1.0, steps: int = 30) -> tuple:
    """The HV = 1 slices of the children's CPTs under ``em.tying`` = ``shared`` | ``hierarchical``.

    Args:
      p0s: 4 arrays [|X|, |X|, 5, 11], the CPTs before the HV; n1s: the HV = 1 weighted counts in
      the same layout (zero for variables that are not HV children); tying: static;
      kappa, l2, lr: float scalars; steps: static int.
    Returns:
      4 arrays [|X|, |X|, 5, 11].
    """
    if tying not in TYINGS[1:]:
        raise ValueError(f"em.tying must be one of {TYINGS[1:]} here, got {tying!r}")
    fit = fit_shared(p0s, n1s, l2, lr, steps)
    shared = shared_columns(p0s, fit.theta)
    if tying == "shared":
        return shared
    return hierarchical_columns(n1s, shared, jnp.asarray(kappa, n1s[0].dtype))
