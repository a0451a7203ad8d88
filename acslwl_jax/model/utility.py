"""Utility and energy of the agent's DDN, and the static grouping of outcomes by utility value.

SPEC §2 "Utility" (paper §3.4, eq:utility_function, eq:energy_sf, eq:energy_sa). The outcome of an
action (sf, sa) is the next observation x' = (D', HA', BT', TVF') (all categories)::

    U(x', a) = -2 D' - |HA' - 5| + 10 TVF' - E_SF(sf) - E_SA(sa)   if BT' = 0
             = -10                          - E_SF(sf) - E_SA(sa)   if BT' = 1
    E_SF(sf) = 1 + 0.1 sqrt(sf),    E_SA(sa) = 1 + 0.1 sqrt(|sa - 5|).

The part of U that depends on x' is the *base utility*; the energy depends on the action only.
SPEC §3 "Utility surprise": since the energy is constant given the action, grouping the 220
outcome states by base utility is the same as grouping them by utility, so the grouping is static
and precomputed here (``UTILITY_GROUP``). States with equal utility value are one outcome of U: the
BT'=1 states (base utility -10) share their group with the BT'=0 states whose base utility is -10.

Shapes: an outcome ``x_next`` is ``int[..., 4]`` ordered (D, HA, BT, TVF); an action is
``int[..., 2]`` ordered (sf, sa); a joint over outcomes is ``float[..., 5, 11, 2, 2]``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from acslwl_jax.vocab import HA_CENTRE, N_BT, N_D, N_HA, N_SA, N_SF, N_TVF

# Cardinalities (SPEC §2): observation variables (D, HA, BT, TVF) and decisions (SF, SA).
OBS_SHAPE = (N_D, N_HA, N_BT, N_TVF)  # (5, 11, 2, 2): 220 outcome states
N_STATES = N_D * N_HA * N_BT * N_TVF  # 220
# Coefficients of the base utility (eq:utility_function); ddn.expected_utility factorises on them.
W_DEPTH = -2.0  # per D' category
W_HEADING = -1.0  # per unit of |HA' - 5|
W_TVF = 10.0  # for TVF' = 1
BUMP_UTILITY = -10.0  # base utility of every BT'=1 outcome


def _np_base_utility(d, ha, bt, tvf):
    """Host-side base utility (float64) of category arrays (broadcasting)."""
    good = W_DEPTH * d + W_HEADING * np.abs(ha - HA_CENTRE) + W_TVF * tvf
    return np.where(bt == 0, good, BUMP_UTILITY).astype(np.float64)


def _build_tables():
    """Base-utility table over the 220 outcomes and its grouping by distinct value."""
    d, ha, bt, tvf = np.meshgrid(
        np.arange(N_D), np.arange(N_HA), np.arange(N_BT), np.arange(N_TVF), indexing="ij"
    )
    table = _np_base_utility(d, ha, bt, tvf)  # (5, 11, 2, 2)
    values, group = np.unique(table, return_inverse=True)  # values sorted ascending
    group = group.reshape(OBS_SHAPE).astype(np.int32)
    one_hot = (group.reshape(-1)[:, None] == np.arange(values.size)[None, :]).astype(np.float64)
    energy_table = (
        1.0 + 0.1 * np.sqrt(np.arange(N_SF))[:, None]
        + 1.0 + 0.1 * np.sqrt(np.abs(np.arange(N_SA) - HA_CENTRE))[None, :]
    )
    return table, values, group, one_hot, energy_table


BASE_UTILITY_TABLE: np.ndarray  # float64[5, 11, 2, 2]: base utility of every outcome state
UTILITY_VALUES: np.ndarray  # float64[G]: sorted distinct base utilities
UTILITY_GROUP: np.ndarray  # int32[5, 11, 2, 2]: index into UTILITY_VALUES of each outcome
ENERGY_TABLE: np.ndarray  # float64[5, 11]: E_SF(sf) + E_SA(sa) for every joint action [sf, sa]
(BASE_UTILITY_TABLE, UTILITY_VALUES, UTILITY_GROUP, _GROUP_ONE_HOT, ENERGY_TABLE) = _build_tables()
N_UTILITY_GROUPS: int = int(UTILITY_VALUES.size)  # G (24 with the paper's utility: -13 .. 10)
for _t in (BASE_UTILITY_TABLE, UTILITY_VALUES, UTILITY_GROUP, _GROUP_ONE_HOT, ENERGY_TABLE):
    _t.setflags(write=False)
del _t


def energy_forward(sf):
    """Energy of Step Forward category ``sf`` (eq:energy_sf): ``E_SF = 1 + 0.1 sqrt(sf)``.

    Args:
      sf: int or float array ``[...]`` of SF categories (0..4).
    Returns:
      float array ``[...]``.
    """
    return 1.0 + 0.1 * jnp.sqrt(jnp.asarray(sf, dtype=jnp.result_type(float)))


def energy_aside(sa):
    """Energy of Step Aside category ``sa`` (eq:energy_sa): ``E_SA = 1 + 0.1 sqrt(|sa - 5|)``.

    Args:
      sa: int or float array ``[...]`` of SA categories (0..10).
    Returns:
      float array ``[...]``.
    """
    sa = jnp.asarray(sa, dtype=jnp.result_type(float))
    return 1.0 + 0.1 * jnp.sqrt(jnp.abs(sa - HA_CENTRE))


def energy(action):
    """Total energy ``E_SF(sf) + E_SA(sa)`` of a joint action.

    Args:
      action: int array ``[..., 2]`` ordered (sf, sa).
    Returns:
      float array ``[...]``.
    """
    action = jnp.asarray(action)
    return energy_forward(action[..., 0]) + energy_aside(action[..., 1])


def base_utility(x_next):
    """Base utility of an outcome (SPEC §2, eq:utility_function without the energy terms).

    ``-2 D' - |HA' - 5| + 10 TVF'`` if ``BT' = 0`` else ``-10``.

    Args:
      x_next: int array ``[..., 4]`` ordered (D', HA', BT', TVF').
    Returns:
      float array ``[...]``.
    """
    x = jnp.asarray(x_next)
    f = jnp.result_type(float)
    d, ha, _, tvf = (x[..., i].astype(f) for i in range(4))
    good = W_DEPTH * d + W_HEADING * jnp.abs(ha - HA_CENTRE) + W_TVF * tvf
    return jnp.where(x[..., 2] == 0, good, jnp.asarray(BUMP_UTILITY, f))


def utility(x_next, action):
    """Utility of outcome ``x_next`` after ``action`` (SPEC §2, eq:utility_function).

    ``U(x', a) = base_utility(x') - E_SF(sf) - E_SA(sa)``.

    Args:
      x_next: int array ``[..., 4]`` ordered (D', HA', BT', TVF').
      action: int array ``[..., 2]`` ordered (sf, sa) (broadcasts against ``x_next``).
    Returns:
      float array ``[...]``.
    """
    return base_utility(x_next) - energy(action)


def utility_values(action):
    """Utility value of each group: ``UTILITY_VALUES - E_SF(sf) - E_SA(sa)``.

    Args:
      action: int array ``[..., 2]`` ordered (sf, sa).
    Returns:
      float array ``[..., G]``, increasing along the last axis.
    """
    e = energy(action)
    return jnp.asarray(UTILITY_VALUES, e.dtype) - e[..., None]


def utility_group(x_next):
    """Group index (into ``UTILITY_VALUES``) of an outcome.

    Args:
      x_next: int array ``[..., 4]`` ordered (D', HA', BT', TVF').
    Returns:
      int32 array ``[...]`` in ``0 .. N_UTILITY_GROUPS - 1``.
    """
    x = jnp.asarray(x_next)
    table = jnp.asarray(UTILITY_GROUP)
    return table[x[..., 0], x[..., 1], x[..., 2], x[..., 3]]


def utility_distribution(joint):
    """Utility distribution ``P_U`` of a predictive joint (SPEC §3 "Utility surprise").

    ``P_U(g) = sum_{x' : group(x') = g} P(x')``, the joint summed over the outcomes sharing one
    utility value. Computed as an elementwise product with a static one-hot table followed by a sum
    (exact in the input dtype on every backend, deterministic: no matmul precision downgrade, no
    scatter atomics).

    Args:
      joint: float array ``[..., 5, 11, 2, 2]``, e.g. ``P(x' | x_t, a*)``.
    Returns:
      float array ``[..., G]`` in the order of ``UTILITY_VALUES``; sums to ``sum(joint)``.
    """
    joint = jnp.asarray(joint)
    flat = joint.reshape(joint.shape[:-4] + (N_STATES, 1))  # (..., 220, 1)
    one_hot = jnp.asarray(_GROUP_ONE_HOT, dtype=joint.dtype)  # (220, G)
    return jnp.sum(flat * one_hot, axis=-2)


def utility_distribution_factorised(p_d, p_ha, p_bt, p_tvf):
    """``P_U`` of a product distribution ``P(D') P(HA') P(BT') P(TVF')`` without the 220-state joint.

    Given BT' = 0 the base utility is ``10 TVF' - (2 D' + |HA' - 5|)``; its distribution is the
    convolution of the three terms: ``q(s) = sum_{2d + m = s} P(D'=d) P(|HA'-5|=m)`` for
    ``s in 0..13``, then shifted by 0 or 10 for TVF'. Every BT' = 1 outcome has base utility -10.
    Equal to :func:`utility_distribution` of the product joint (``tests/test_utility.py``).

    Args:
      p_d: float[..., 5]; p_ha: float[..., 11]; p_bt: float[..., 2]; p_tvf: float[..., 2].
    Returns:
      float[..., G] in the order of ``UTILITY_VALUES`` (the integers -13..10).
    """
    centre = HA_CENTRE
    p_m = jnp.concatenate(
        [p_ha[..., centre:centre + 1]]
        + [p_ha[..., centre - k:centre - k + 1] + p_ha[..., centre + k:centre + k + 1]
           for k in range(1, centre + 1)], axis=-1)  # (..., 6): P(|HA'-5| = m)
    lead = [(0, 0)] * (p_m.ndim - 1)
    q = sum(jnp.pad(p_d[..., d:d + 1] * p_m, lead + [(2 * d, 8 - 2 * d)]) for d in range(5))  # (..., 14)
    q_rev = q[..., ::-1]  # index 13 - s: utility -s (TVF'=0) at group 13 - s
    free = (p_tvf[..., 0:1] * jnp.pad(q_rev, lead + [(0, 10)])
            + p_tvf[..., 1:2] * jnp.pad(q_rev, lead + [(10, 0)]))  # (..., 24)
    bump_group = int(np.searchsorted(UTILITY_VALUES, BUMP_UTILITY))
    bump = jnp.zeros(free.shape[-1], free.dtype).at[bump_group].set(1.0)
    return p_bt[..., 0:1] * free + p_bt[..., 1:2] * bump
