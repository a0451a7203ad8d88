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

**Weights are parameters** (issue #15): every constant of U is a field of the frozen, hashable
:class:`Utility` (config group ``utility``), :data:`PAPER_UTILITY` holds the paper's values::

    U(x', a) = w_D D' + w_HA |HA' - 5| + w_TVF TVF' - E_SF(sf) - E_SA(sa)   if BT' = 0
             = w_BT                                 - E_SF(sf) - E_SA(sa)   if BT' = 1
    E_SF(sf) = 1 + e sqrt(sf),    E_SA(sa) = 1 + e sqrt(|sa - 5|),
    (w_D, w_HA, w_TVF, w_BT, e) = (-2, -1, 10, -10, 0.1) in the paper.

The weights decide which outcomes share a utility value, hence the number of groups G of ``P_U``
(a shape), so a :class:`Utility` is *static* data: it is registered as a static pytree node
(no leaves; its value is part of the tree structure), travels inside ``RolloutParams`` and selects
the compiled function; the grouping tables are derived from it once per value on the host
(:meth:`Utility.tables`). The module constants (``W_DEPTH``, ``UTILITY_GROUP``, ...) are those of
:data:`PAPER_UTILITY`.

Shapes: an outcome ``x_next`` is ``int[..., 4]`` ordered (D, HA, BT, TVF); an action is
``int[..., 2]`` ordered (sf, sa); a joint over outcomes is ``float[..., 5, 11, 2, 2]``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.vocab import HA_CENTRE, N_BT, N_D, N_HA, N_SA, N_SF, N_TVF

# Cardinalities (SPEC §2): observation variables (D, HA, BT, TVF) and decisions (SF, SA).
OBS_SHAPE = (N_D, N_HA, N_BT, N_TVF)  # (5, 11, 2, 2): 220 outcome states
N_STATES = N_D * N_HA * N_BT * N_TVF  # 220
# Values of equal utility closer than this are one outcome of U (float weights: rounding noise).
_VALUE_DECIMALS = 9


class UtilityTables(NamedTuple):
    """Host-side (NumPy, read-only) tables derived from one :class:`Utility`."""

    base: np.ndarray  # float64[5, 11, 2, 2]: base utility of every outcome state
    values: np.ndarray  # float64[G]: sorted distinct base utilities
    group: np.ndarray  # int32[5, 11, 2, 2]: index into values of each outcome
    one_hot: np.ndarray  # float64[220, G]: group membership of the flattened outcomes
    free_one_hot: np.ndarray  # float64[60, G]: group of each BT'=0 outcome (d, |HA'-5|, TVF')
    bump_group: int  # the group of the BT'=1 outcomes
    energy: np.ndarray  # float64[5, 11]: E_SF(sf) + E_SA(sa) for every joint action [sf, sa]


@dataclasses.dataclass(frozen=True)
class Utility:
    """The weights of the utility function (eq:utility_function, eq:energy_sf, eq:energy_sa).

    Attributes (config keys ``utility.*``; the paper's values are the defaults):
      depth: w_D, utility per D' category (-2).
      heading: w_HA, utility per unit of |HA' - 5| (-1).
      tvf: w_TVF, utility of TVF' = 1 (10).
      bump: w_BT, the base utility of every BT' = 1 outcome (-10).
      energy_scale: e in E_SF = 1 + e sqrt(sf) and E_SA = 1 + e sqrt(|sa - 5|) (0.1).

    Frozen and hashable: it is static data (see the module docstring).
    """

    depth: float = -2.0
    heading: float = -1.0
    tvf: float = 10.0
    bump: float = -10.0
    energy_scale: float = 0.1

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, float(getattr(self, f.name)))

    @property
    def paper_grouping(self) -> bool:
        """True when the base-utility weights are the paper's (the integer convolution of P_U applies)."""
        return (self.depth, self.heading, self.tvf, self.bump) == (-2.0, -1.0, 10.0, -10.0)

    def tables(self) -> UtilityTables:
        """The grouping and energy tables of these weights (computed once per value, cached)."""
        return _build_tables(self)


jax.tree_util.register_static(Utility)

PAPER_UTILITY = Utility()  # the paper's utility (SPEC §2)


def _np_base_utility(d, ha, bt, tvf, w: Utility = PAPER_UTILITY):
    """Host-side base utility (float64) of category arrays (broadcasting)."""
    good = w.depth * d + w.heading * np.abs(ha - HA_CENTRE) + w.tvf * tvf
    return np.where(bt == 0, good, w.bump).astype(np.float64)


@functools.lru_cache(maxsize=64)
def _build_tables(w: Utility) -> UtilityTables:
    """Base-utility table over the 220 outcomes, its grouping by distinct value, and the energy."""
    d, ha, bt, tvf = np.meshgrid(
        np.arange(N_D), np.arange(N_HA), np.arange(N_BT), np.arange(N_TVF), indexing="ij"
    )
    table = np.round(_np_base_utility(d, ha, bt, tvf, w), _VALUE_DECIMALS)  # (5, 11, 2, 2)
    values, group = np.unique(table, return_inverse=True)  # values sorted ascending
    group = group.reshape(OBS_SHAPE).astype(np.int32)
    one_hot = (group.reshape(-1)[:, None] == np.arange(values.size)[None, :]).astype(np.float64)
    # BT' = 0 outcomes by (D', m = |HA' - 5|, TVF'): their value and group (factorised P_U).
    dd, mm, tt = np.meshgrid(np.arange(N_D), np.arange(HA_CENTRE + 1), np.arange(N_TVF), indexing="ij")
    free = np.round(w.depth * dd + w.heading * mm + w.tvf * tt, _VALUE_DECIMALS).reshape(-1)
    free_one_hot = (np.searchsorted(values, free)[:, None] == np.arange(values.size)[None, :])
    bump_group = int(np.searchsorted(values, np.round(w.bump, _VALUE_DECIMALS)))
    e = w.energy_scale
    energy_table = (
        1.0 + e * np.sqrt(np.arange(N_SF))[:, None]
        + 1.0 + e * np.sqrt(np.abs(np.arange(N_SA) - HA_CENTRE))[None, :]
    )
    out = UtilityTables(table, values, group, one_hot, free_one_hot.astype(np.float64), bump_group,
                        energy_table)
    for t in out:
        if isinstance(t, np.ndarray):
            t.setflags(write=False)
    return out


# The paper's utility as module constants (ddn.expected_utility factorises on the coefficients).
W_DEPTH = PAPER_UTILITY.depth  # per D' category
W_HEADING = PAPER_UTILITY.heading  # per unit of |HA' - 5|
W_TVF = PAPER_UTILITY.tvf  # for TVF' = 1
BUMP_UTILITY = PAPER_UTILITY.bump  # base utility of every BT'=1 outcome
_PAPER = PAPER_UTILITY.tables()
BASE_UTILITY_TABLE: np.ndarray = _PAPER.base  # float64[5, 11, 2, 2]: base utility of every outcome
UTILITY_VALUES: np.ndarray = _PAPER.values  # float64[G]: sorted distinct base utilities
UTILITY_GROUP: np.ndarray = _PAPER.group  # int32[5, 11, 2, 2]: index into UTILITY_VALUES of each outcome
ENERGY_TABLE: np.ndarray = _PAPER.energy  # float64[5, 11]: E_SF(sf) + E_SA(sa) for every action [sf, sa]
N_UTILITY_GROUPS: int = int(UTILITY_VALUES.size)  # G (24 with the paper's utility: -13 .. 10)


def n_groups(w: Utility = PAPER_UTILITY) -> int:
    """G, the number of distinct utility values of ``w`` (the length of ``P_U``)."""
    return int(w.tables().values.size)


def energy_forward(sf, w: Utility = PAPER_UTILITY):
    """Energy of Step Forward category ``sf`` (eq:energy_sf): ``E_SF = 1 + e sqrt(sf)`` (e = 0.1).

    Args:
      sf: int or float array ``[...]`` of SF categories (0..4).
      w: the utility weights (``w.energy_scale`` is e).
    Returns:
      float array ``[...]``.
    """
    return 1.0 + w.energy_scale * jnp.sqrt(jnp.asarray(sf, dtype=jnp.result_type(float)))


def energy_aside(sa, w: Utility = PAPER_UTILITY):
    """Energy of Step Aside category ``sa`` (eq:energy_sa): ``E_SA = 1 + e sqrt(|sa - 5|)`` (e = 0.1).

    Args:
      sa: int or float array ``[...]`` of SA categories (0..10).
      w: the utility weights.
    Returns:
      float array ``[...]``.
    """
    sa = jnp.asarray(sa, dtype=jnp.result_type(float))
    return 1.0 + w.energy_scale * jnp.sqrt(jnp.abs(sa - HA_CENTRE))


def energy(action, w: Utility = PAPER_UTILITY):
    """Total energy ``E_SF(sf) + E_SA(sa)`` of a joint action.

    Args:
      action: int array ``[..., 2]`` ordered (sf, sa).
      w: the utility weights.
    Returns:
      float array ``[...]``.
    """
    action = jnp.asarray(action)
    return energy_forward(action[..., 0], w) + energy_aside(action[..., 1], w)


def base_utility(x_next, w: Utility = PAPER_UTILITY):
    """Base utility of an outcome (SPEC §2, eq:utility_function without the energy terms).

    ``w_D D' + w_HA |HA' - 5| + w_TVF TVF'`` if ``BT' = 0`` else ``w_BT`` (paper: -2, -1, 10, -10).

    Args:
      x_next: int array ``[..., 4]`` ordered (D', HA', BT', TVF').
      w: the utility weights.
    Returns:
      float array ``[...]``.
    """
    x = jnp.asarray(x_next)
    f = jnp.result_type(float)
    d, ha, _, tvf = (x[..., i].astype(f) for i in range(4))
    good = w.depth * d + w.heading * jnp.abs(ha - HA_CENTRE) + w.tvf * tvf
    return jnp.where(x[..., 2] == 0, good, jnp.asarray(w.bump, f))


def utility(x_next, action, w: Utility = PAPER_UTILITY):
    """Utility of outcome ``x_next`` after ``action`` (SPEC §2, eq:utility_function).

    ``U(x', a) = base_utility(x') - E_SF(sf) - E_SA(sa)``.

    Args:
      x_next: int array ``[..., 4]`` ordered (D', HA', BT', TVF').
      action: int array ``[..., 2]`` ordered (sf, sa) (broadcasts against ``x_next``).
      w: the utility weights.
    Returns:
      float array ``[...]``.
    """
    return base_utility(x_next, w) - energy(action, w)


def utility_values(action, w: Utility = PAPER_UTILITY):
    """Utility value of each group: ``values - E_SF(sf) - E_SA(sa)``.

    Args:
      action: int array ``[..., 2]`` ordered (sf, sa).
      w: the utility weights.
    Returns:
      float array ``[..., G]``, increasing along the last axis.
    """
    e = energy(action, w)
    return jnp.asarray(w.tables().values, e.dtype) - e[..., None]


def utility_group(x_next, w: Utility = PAPER_UTILITY):
    """Group index (into the sorted distinct values) of an outcome.

    Args:
      x_next: int array ``[..., 4]`` ordered (D', HA', BT', TVF').
      w: the utility weights.
    Returns:
      int32 array ``[...]`` in ``0 .. G - 1``.
    """
    x = jnp.asarray(x_next)
    table = jnp.asarray(w.tables().group)
    return table[x[..., 0], x[..., 1], x[..., 2], x[..., 3]]


def utility_distribution(joint, w: Utility = PAPER_UTILITY):
    """Utility distribution ``P_U`` of a predictive joint (SPEC §3 "Utility surprise").

    ``P_U(g) = sum_{x' : group(x') = g} P(x')``, the joint summed over the outcomes sharing one
    utility value. Computed as an elementwise product with a static one-hot table followed by a sum
    (exact in the input dtype on every backend, deterministic: no matmul precision downgrade, no
    scatter atomics).

    Args:
      joint: float array ``[..., 5, 11, 2, 2]``, e.g. ``P(x' | x_t, a*)``.
      w: the utility weights (they set the grouping).
    Returns:
      float array ``[..., G]`` in the order of the sorted values; sums to ``sum(joint)``.
    """
    joint = jnp.asarray(joint)
    flat = joint.reshape(joint.shape[:-4] + (N_STATES, 1))  # (..., 220, 1)
    one_hot = jnp.asarray(w.tables().one_hot, dtype=joint.dtype)  # (220, G)
    return jnp.sum(flat * one_hot, axis=-2)


def _abs_heading(p_ha):
    """``P(|HA' - 5| = m)`` for m = 0..5, float[..., 6]."""
    centre = HA_CENTRE
    return jnp.concatenate(
        [p_ha[..., centre:centre + 1]]
        + [p_ha[..., centre - k:centre - k + 1] + p_ha[..., centre + k:centre + k + 1]
           for k in range(1, centre + 1)], axis=-1)


def utility_distribution_factorised(p_d, p_ha, p_bt, p_tvf, w: Utility = PAPER_UTILITY):
    """``P_U`` of a product distribution ``P(D') P(HA') P(BT') P(TVF')`` without the 220-state joint.

    Given BT' = 0 the paper's base utility is ``10 TVF' - (2 D' + |HA' - 5|)``; its distribution is
    the convolution of the three terms: ``q(s) = sum_{2d + m = s} P(D'=d) P(|HA'-5|=m)`` for
    ``s in 0..13``, then shifted by 0 or 10 for TVF'. Every BT' = 1 outcome has base utility -10.
    For other weights the BT' = 0 mass is the 60-state product over (D', |HA'-5|, TVF') grouped by
    a static one-hot table. Equal to :func:`utility_distribution` of the product joint
    (``tests/test_utility.py``).

    Args:
      p_d: float[..., 5]; p_ha: float[..., 11]; p_bt: float[..., 2]; p_tvf: float[..., 2].
      w: the utility weights.
    Returns:
      float[..., G] in the order of the sorted values (the integers -13..10 for the paper's).
    """
    p_m = _abs_heading(p_ha)  # (..., 6): P(|HA'-5| = m)
    lead = [(0, 0)] * (p_m.ndim - 1)
    tables = w.tables()
    if w.paper_grouping:
        q = sum(jnp.pad(p_d[..., d:d + 1] * p_m, lead + [(2 * d, 8 - 2 * d)]) for d in range(5))  # (..., 14)
        q_rev = q[..., ::-1]  # index 13 - s: utility -s (TVF'=0) at group 13 - s
        free = (p_tvf[..., 0:1] * jnp.pad(q_rev, lead + [(0, 10)])
                + p_tvf[..., 1:2] * jnp.pad(q_rev, lead + [(10, 0)]))  # (..., 24)
    else:
        prod = (p_d[..., :, None, None] * p_m[..., None, :, None] * p_tvf[..., None, None, :])
        flat = prod.reshape(prod.shape[:-3] + (-1, 1))  # (..., 60, 1)
        free = jnp.sum(flat * jnp.asarray(tables.free_one_hot, p_d.dtype), axis=-2)  # (..., G)
    bump = jnp.zeros(free.shape[-1], free.dtype).at[tables.bump_group].set(1.0)
    return p_bt[..., 0:1] * free + p_bt[..., 1:2] * bump
