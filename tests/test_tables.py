"""The agent's tables (model/tables.py) against the per-transition definitions they replace in the step.

* Every entry of the tables of 220 states x 20 outcomes (s, P) and 220 states x every utility value
  (C_S of P_U, P_U) equals what ``rollout.step_surprises`` (the model/ functions: predictive
  marginals, ``surprise.signed_information``, ``utility.utility_distribution_factorised``,
  ``surprise.utility_surprise``) gives for the same transition, bit for bit, for a model with an
  active hidden variable, the paper prior and non-paper utility weights.
* The rollout that gathers from the tables (``rollout.record`` + ``rollout.expand``) against the
  previous rollout, kept here as its definition (every step observes, looks the MEU action up, steps
  the environment and computes ``step_surprises`` inside the scan): the same trajectories, actions,
  positions, bumps, rejections and latent events, exactly; C_S, s and C_U equal up to the rounding
  of the previous in-scan evaluation (XLA fuses the per-step computation into the scan body, where
  it rounds some logs and sums differently than the same functions evaluated outside a scan).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax.engine import batching, rollout
from acslwl_jax.engine.worlds import detour
from acslwl_jax.model import ddn, env, spaces, utility
from acslwl_jax.model import tables as tables_lib

T_MAX = 60


def active_model(seed: int = 0) -> ddn.DDN:
    """The paper prior with P(HV=1 | x) in [0.1, 0.9] and distinct h = 1 slices (every variable a child)."""
    rng = np.random.default_rng(seed)
    cpts = []
    for t in ddn.paper_prior().cpts:
        t = np.asarray(t, np.float64)
        noise = rng.gamma(1.0, size=t.shape[:-1])
        noise /= noise.sum(axis=0, keepdims=True)
        cpts.append(np.stack([t[..., 0], 0.5 * t[..., 0] + 0.5 * noise], axis=-1))
    return ddn.DDN(cpts=tuple(jnp.asarray(c, jnp.float32) for c in cpts),
                   hv=jnp.asarray(rng.uniform(0.1, 0.9, size=ddn.HV_SHAPE), jnp.float32),
                   parents=jnp.ones(4, bool), children=jnp.ones(4, bool))


CASES = {
    "active_hv": (active_model(), utility.PAPER_UTILITY),
    "paper_prior": (ddn.paper_prior(), utility.PAPER_UTILITY),
    "other_weights": (active_model(1), utility.Utility(depth=-1.5, heading=-0.7, tvf=6.0, bump=-8.0,
                                                      energy_scale=0.3)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_table_entry_is_the_step_surprise_of_its_transition(case):
    model, w = CASES[case]
    params = rollout.make_rollout_params(env.EnvParams(), utility_weights=w)
    agent = jax.jit(rollout.agent_of)(model, params)
    states = jnp.asarray(tables_lib.STATES)
    action, meu = agent.actions, agent.meus
    # Every (x_t, x_{t+1}) pair of the 220 x 220 states: each outcome of each variable and each
    # utility value occurs (x_{t+1} ranges over the full joint).
    ref = jax.jit(jax.vmap(lambda x, a, m: jax.vmap(
        lambda xn: rollout.step_surprises(model, x, a, xn, m, params))(states)))(states, action, meu)
    cols = np.asarray(tables_lib.outcome_columns(tables_lib.STATES))  # [220 (x'), 4]
    s, p = np.asarray(agent.s)[:, cols], np.asarray(agent.p)[:, cols]  # [220 (x), 220 (x'), 4]
    np.testing.assert_array_equal(s, np.asarray(ref.s))
    np.testing.assert_array_equal(np.abs(s), np.asarray(ref.c_s))
    np.testing.assert_array_equal(p, np.asarray(ref.p_obs))
    group = np.asarray(utility.utility_group(tables_lib.STATES, w))  # [220 (x')]
    cs_u, p_u = np.asarray(agent.cs_u)[:, group], np.asarray(agent.p_u)[:, group]
    np.testing.assert_array_equal(cs_u, np.abs(np.asarray(ref.c_u)))
    np.testing.assert_array_equal(p_u, np.asarray(ref.p_u_obs))
    assert np.isfinite(np.asarray(agent.s)).all() and (np.asarray(agent.cs_u) >= 0).all()
    # The policy of the tables is the model's MEU decision of every state.
    pol = ddn.policy_of(model, w)
    np.testing.assert_array_equal(np.asarray(agent.policy.action), np.asarray(pol.action))


def previous_rollout(key, model, params, t_max):
    """The rollout before the tables (its definition): every surprise computed inside the scan."""
    ep = params.env
    tabs = ddn.step_tables(model, params.utility)
    policy = ddn.policy_table(tabs, params.utility)

    def body(state, t):
        key_act, key_env = jax.random.split(jax.random.fold_in(key, t))
        active = ~state.done
        x = spaces.discretize_observation(env.observe(state, ep), ep)
        action, meu = ddn.lookup(policy, x)
        value = spaces.action_to_continuous(key_act, action)
        new_state, info = env.step(key_env, state, value, ep)
        x_next = spaces.discretize_observation(env.observe(new_state, ep), ep)
        st = rollout.step_surprises_from_tables(tabs, x, action, x_next, meu, params)
        return new_state, dict(pos=state.pos, pos_next=new_state.pos, x=x, x_next=x_next, action=action,
                               action_value=value, bumped=info.bumped & active, active=active,
                               reached=new_state.done, c_s=st.c_s, s=st.s, c_u=st.c_u, ip_hv=st.ip_hv,
                               reject=st.reject & active, latent=st.latent & active, utility=st.utility)

    return jax.lax.scan(body, env.reset(key, ep), jnp.arange(t_max))[1]


@pytest.mark.parametrize("barrier", [True, False])
@pytest.mark.parametrize("which", ["paper_prior", "active_hv"])
def test_rollout_from_tables_equals_the_previous_rollout(which, barrier):
    model = ddn.paper_prior() if which == "paper_prior" else active_model(2)
    params = rollout.make_rollout_params(env.make_env_params(barrier=barrier))
    keys = batching.seed_keys(5, 0, 64)
    new = batching.blocked(lambda k: rollout.rollout(k, detour.DETOUR, params.env, model, params, T_MAX))
    old = batching.blocked(lambda k: previous_rollout(k, model, params, T_MAX))
    a = jax.device_get(jax.jit(lambda k: new((k,)))(keys))
    b = jax.device_get(jax.jit(lambda k: old((k,)))(keys))
    for name in ("pos", "pos_next", "x", "x_next", "action", "action_value", "bumped", "active", "reached",
                 "reject", "latent", "utility"):
        np.testing.assert_array_equal(getattr(a, name), b[name], err_msg=name)
    for name in ("c_s", "s", "c_u", "ip_hv"):
        np.testing.assert_allclose(getattr(a, name), b[name], rtol=0, atol=2e-6, err_msg=name)
    assert a.active.any() and a.reject.any() and (a.bumped.any() or not barrier)
    if which == "paper_prior" and barrier:  # the fence surprises the prior: latent events occur
        assert a.latent.any()
