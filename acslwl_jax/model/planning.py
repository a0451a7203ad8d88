"""Planning past one step: the policy table from H finite-horizon backups (SPEC §5 "Planning horizon").

The paper's DDN chooses by MEU, one step ahead (its POMDP with gamma = 0, paper §3.4, eq:MEU): a
detour that needs several side steps with no immediate gain is never chosen. With ``agent.horizon``
= H > 1 the policy table of a model comes from H backups over the 220 observation states
x = (D, HA, BT, TVF)::

    Q_k(x, a) = sum_{x'} P(x' | x, a) [U(x', a) + gamma V_{k-1}(x')]
              = EU_1(x, a) + gamma E[V_{k-1}(x') | x, a],
    V_k(x)    = max_a Q_k(x, a),    V_0 = 0,    k = 1..H,

with ``gamma = agent.gamma`` and ``P(x' | x, a) = sum_h P(HV=h | x) prod_X T_X[x'_X, x_X, a, h]`` the
HV-marginalised product of the CPTs (SPEC §2 "MEU"). The chosen action is ``argmax_a Q_H(x, a)``
(ties: the lowest flat index ``sf * 11 + sa``, as MEU). ``Q_1 = EU_1`` is the MEU table of
:func:`acslwl_jax.model.ddn.eu_table`, so H = 1 is the paper's MEU policy bit for bit (the same
function). The surprise statistics keep the one-step prediction: the :class:`~acslwl_jax.model.ddn.Policy`
carries ``EU_1(x, a*)``, the chosen action's expected immediate utility, against which C_U scores the
observed utility (equal to MEU(t) when H = 1).

**The expectation of V** (:func:`expected_next_value`) is contracted one factor at a time, never as
a 220 x 55 x 220 transition tensor: given (a, h) the next observation variables are independent, so
with V as a table V[d', ha', bt', tvf']::

    W_1[d', ha', bt', tvf, a, h] = sum_{tvf'} V[d', ha', bt', tvf'] T_TVF[tvf', tvf, a, h]
    W_2[d', ha', bt,  tvf, a, h] = sum_{bt'}  W_1[..]  T_BT[bt', bt, a, h]
    W_3[d', ha,  bt,  tvf, a, h] = sum_{ha'}  W_2[..]  T_HA[ha', ha, a, h]
    W_4[d,  ha,  bt,  tvf, a, h] = sum_{d'}   W_3[..]  T_D[d', d, a, h]
    E[V(x') | x, a] = (1 - P(HV=1 | x)) W_4[x, a, 0] + P(HV=1 | x) W_4[x, a, 1].

The largest intermediate has 220 x 110 entries (one seed), and a backup costs about 5e5 multiply-adds.
Everything is jit- and vmap-able over models (H is static, gamma traced).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import utility as _u
from acslwl_jax.types import Array
from acslwl_jax.vocab import N_ACTIONS, N_SA

_HIGHEST = jax.lax.Precision.HIGHEST  # full float32 products on GPUs too (no TF32)


def expected_next_value(model: ddn_lib.DDN, value: Array) -> Array:
    """``E[V(x') | x, a]`` for every state x and action a (module docstring), float[5, 11, 2, 2, 5, 11].

    Args:
      model: a ``DDN``.
      value: float[5, 11, 2, 2], V[d', ha', bt', tvf'].
    Returns:
      float[5, 11, 2, 2, 5, 11] over (d, ha, bt, tvf, sf, sa).
    """
    t_d, t_ha, t_bt, t_tvf = model.cpts  # [x', x, sf, sa, h]
    w = jnp.einsum("DHBT,Ttsah->DHBtsah", value, t_tvf, precision=_HIGHEST)
    w = jnp.einsum("DHBtsah,Bbsah->DHbtsah", w, t_bt, precision=_HIGHEST)
    w = jnp.einsum("DHbtsah,Hxsah->Dxbtsah", w, t_ha, precision=_HIGHEST)
    w = jnp.einsum("Dxbtsah,Ddsah->dxbtsah", w, t_d, precision=_HIGHEST)  # [5, 11, 2, 2, 5, 11, 2]
    k = ddn_lib.hv_card(model)
    ph = model.hv[..., None, None] if k == 2 else model.hv[..., None, None, :]
    return ddn_lib.mix([w[..., h] for h in range(k)], ph)


def q_table(model: ddn_lib.DDN, w: _u.Utility = _u.PAPER_UTILITY, horizon: int = 1, gamma=0.9):
    """``(Q_H, EU_1)`` of every state and action (module docstring), each float[5, 11, 2, 2, 5, 11].

    Args:
      model: a ``DDN``; w: the utility weights (static); horizon: static int H >= 1;
      gamma: float scalar in [0, 1], the discount (traced).
    Returns:
      ``(q, eu)``: ``Q_H[x, a]`` and ``EU_1[x, a]`` (``q is eu`` when H = 1).
    """
    if horizon < 1:
        raise ValueError(f"agent.horizon must be an integer >= 1, got {horizon}")
    eu = ddn_lib.eu_table(ddn_lib.step_tables(model, w), w)
    if horizon == 1:
        return eu, eu
    gamma = jnp.asarray(gamma, eu.dtype)

    def backup(_, v):  # V_{k-1} -> V_k
        return jnp.max(eu + gamma * expected_next_value(model, v), axis=(-2, -1))

    v = jax.lax.fori_loop(0, horizon - 2, backup, jnp.max(eu, axis=(-2, -1)))  # V_{H-1}
    return eu + gamma * expected_next_value(model, v), eu


def policy_of(model: ddn_lib.DDN, w: _u.Utility = _u.PAPER_UTILITY, horizon: int = 1, gamma=0.9) -> ddn_lib.Policy:
    """The :class:`~acslwl_jax.model.ddn.Policy` of a model with planning horizon H (SPEC §5).

    ``action[x] = argmax_a Q_H(x, a)`` (ties: the lowest flat index ``sf * 11 + sa``) and
    ``meu[x] = EU_1(x, action[x])``. H = 1 is :func:`acslwl_jax.model.ddn.policy_of` (the same call).

    Args:
      model: a ``DDN``; w: utility weights (static); horizon: static int >= 1; gamma: float scalar.
    Returns:
      a ``Policy`` (action int32[5, 11, 2, 2, 2], meu float[5, 11, 2, 2]).
    """
    if horizon == 1:
        return ddn_lib.policy_of(model, w)
    q, eu = q_table(model, w, horizon, gamma)
    action, _ = ddn_lib.argmax_action(q)
    idx = action[..., 0] * N_SA + action[..., 1]
    eu1 = jnp.take_along_axis(eu.reshape(eu.shape[:-2] + (N_ACTIONS,)), idx[..., None], axis=-1)[..., 0]
    return ddn_lib.Policy(action, eu1)
