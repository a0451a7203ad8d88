"""The agent's tables for an epoch: its MEU decision and the surprise of every outcome, per state x_t.

The model is fixed between fits and every variable is discrete, so everything a step computes for
the observed state x_t is a function of x_t alone once the MEU action a* = a*(x_t) is chosen
(eq:MEU): the predictive marginal ``P(X' | x_t, a*)`` of each observation variable, the signed
standardised information ``s`` of each of its values (eq:surprise_coefficient: ``C_S = |s|``), the
utility distribution ``P_U(. | x_t, a*)`` and the surprise coefficient of each utility value
(eq:Utility_surprise: ``C_U = sign * C_S``, the sign set by the realised utility against MEU(x_t)).
:func:`agent_tables` computes them for all 220 states once per fit (with the policy); the step
then gathers the row of x_t and the column of the outcome.

The tables are built with the definitions of :mod:`acslwl_jax.model.surprise`,
:mod:`acslwl_jax.model.ddn` and :mod:`acslwl_jax.model.utility`, which remain the reference:
``tests/test_tables.py`` checks every entry against :func:`acslwl_jax.engine.rollout.step_surprises`
of the same transition, bit for bit.

Shapes: a state is the flat index ``((d * 11 + ha) * 2 + bt) * 2 + tvf`` in ``0..219``
(:func:`state_index`, :data:`STATES`); the outcome of variable X with value v is column
``OUTCOME_OFFSET[X] + v`` of the 20 outcome columns (D 0-4, HA 5-15, BT 16-17, TVF 18-19).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import surprise, utility
from acslwl_jax.types import Array
from acslwl_jax.vocab import N_STATES, OBS_CARDS

#: Every observation state x_t = (D, HA, BT, TVF) in flat-index order, int32[220, 4].
STATES = np.stack(np.meshgrid(*[np.arange(n) for n in OBS_CARDS], indexing="ij"), axis=-1).reshape(-1, 4)
STATES = STATES.astype(np.int32)
STATES.setflags(write=False)
#: First outcome column of each variable (D, HA, BT, TVF) among the 20 outcome columns.
OUTCOME_OFFSET = tuple(int(v) for v in np.cumsum((0,) + OBS_CARDS[:-1]))
N_OUTCOMES = int(sum(OBS_CARDS))  # 20


def state_index(x: Array) -> Array:
    """Flat index of an observation, ``((d * 11 + ha) * 2 + bt) * 2 + tvf``: int[..., 4] -> int32[...]."""
    x = jnp.asarray(x, jnp.int32)
    return ((x[..., 0] * OBS_CARDS[1] + x[..., 1]) * OBS_CARDS[2] + x[..., 2]) * OBS_CARDS[3] + x[..., 3]


def outcome_columns(x_next: Array) -> Array:
    """The outcome column of each variable's value: int[..., 4] -> int32[..., 4] in ``0..19``."""
    return jnp.asarray(x_next, jnp.int32) + jnp.asarray(OUTCOME_OFFSET, jnp.int32)


class AgentTables(NamedTuple):
    """One model's decision and surprise tables over the 220 states x_t (a seed axis first when vmapped).

    Every row is for the MEU action of its state, ``a*(x_t) = policy.action[x_t]``.
    """

    policy: ddn_lib.Policy  # a*(x_t) and MEU(x_t) (eq:MEU)
    s: Array  # float[220, 20]: s of value v of X under P(X' | x_t, a*) (column OUTCOME_OFFSET[X] + v)
    p: Array  # float[220, 20]: P(X' = v | x_t, a*) before any floor
    cs_u: Array  # float[220, G]: C_S of utility value g under P_U(. | x_t, a*) (|C_U|)
    p_u: Array  # float[220, G]: P_U(g | x_t, a*) before any floor

    @property
    def actions(self) -> Array:
        """a*(x_t) by flat state index, int32[220, 2]."""
        return self.policy.action.reshape(self.policy.action.shape[:-5] + (N_STATES, 2))

    @property
    def meus(self) -> Array:
        """MEU(x_t) by flat state index, float[220]."""
        return self.policy.meu.reshape(self.policy.meu.shape[:-4] + (N_STATES,))


def state_row(tables: ddn_lib.StepTables, x: Array, action: Array, p_floor, v_floor,
              w: utility.Utility = utility.PAPER_UTILITY):
    """One row of :class:`AgentTables`: the surprise of every outcome of (x_t, a) under ``model``.

    Per variable X, with the HV-marginalised predictive ``P(X' | x_t, a) = (1 - h) T_X[:, x, a, 0] +
    h T_X[:, x, a, 1]`` (``h = P(HV=1 | x_t)``): ``s(v) = surprise.signed_information(P, v)`` for
    every value v. Utility: ``P_U = (1 - h) P_U(. | 0) + h P_U(. | 1)`` with ``P_U(. | h)`` the
    utility distribution of the product of the per-h columns, and ``C_S(g || P_U)`` for every
    utility value g (``surprise.surprise_coefficient``). The same operations, in the same order,
    as :func:`acslwl_jax.engine.rollout.step_surprises_from_tables` for one observed outcome.

    Args:
      tables: ``ddn.step_tables(model, w)`` of the agent's DDN; x: int32[4]; action: int32[2];
      p_floor, v_floor: the numerical floors (SPEC §3); w: the utility weights (static).
    Returns:
      ``(s float[20], p float[20], cs_u float[G], p_u float[G])``.
    """
    cols, ph = ddn_lib.predictive_by_hv_from_tables(tables, x, action)  # 4 x [K (h), n_X]
    marginals = [ddn_lib.mix([c[h] for h in range(c.shape[0])], ph) for c in cols]
    s = [jax.vmap(lambda v, m=m: surprise.signed_information(m, v, p_floor, v_floor))(jnp.arange(m.shape[0]))
         for m in marginals]
    p_u_h = utility.utility_distribution_factorised(*cols, w=w)  # [K (h), G]
    p_u = ddn_lib.mix([p_u_h[h] for h in range(p_u_h.shape[0])], ph)
    cs_u = jax.vmap(lambda g: surprise.surprise_coefficient(p_u, g, p_floor, v_floor))(jnp.arange(p_u.shape[0]))
    return jnp.concatenate(s), jnp.concatenate(marginals), cs_u, p_u


def agent_tables(model: ddn_lib.DDN, policy: ddn_lib.Policy, p_floor, v_floor,
                 w: utility.Utility = utility.PAPER_UTILITY) -> AgentTables:
    """The :class:`AgentTables` of a model and its policy (``ddn.policy_of(model, w)``).

    Args:
      model: the agent's DDN; policy: its MEU decisions under ``w``;
      p_floor, v_floor: float scalars (``surprise.p_floor``, ``surprise.v_floor``); w: utility weights.
    Returns:
      :class:`AgentTables` with rows for the 220 states in flat-index order.
    """
    tables = ddn_lib.step_tables(model, w)
    states = jnp.asarray(STATES)
    actions = policy.action.reshape(N_STATES, 2)
    s, p, cs_u, p_u = jax.vmap(lambda x, a: state_row(tables, x, a, p_floor, v_floor, w))(states, actions)
    return AgentTables(policy, s, p, cs_u, p_u)


__all__ = ["AgentTables", "N_OUTCOMES", "OUTCOME_OFFSET", "STATES", "agent_tables", "outcome_columns",
           "state_index", "state_row"]
