"""agent.horizon / agent.gamma (SPEC §5 "Planning horizon"): the policy table from H backups.

- H = 1 is the MEU policy bit for bit (the same function; the digests of b09cb49 are in test_tying.py);
- H > 1 equals a NumPy value iteration over the materialised 220 x 55 x 220 transition (with and
  without the HV), and the policy's ``meu`` is the chosen action's one-step EU_1;
- on a hand-made model whose goal needs three side steps, H = 1 (2, 3) never takes the first one and
  H = 4 takes all three;
- in a phase-2 run with H = 2 the rollout follows the planned policy and scores C_U against EU_1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax import params
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.engine import epoch, experiment, rollout
from acslwl_jax.model import ddn, em, planning
from acslwl_jax.model import utility as u
from acslwl_jax.reference import numpy_reference as ref

W = u.PAPER_UTILITY
POLICY = jax.jit(planning.policy_of, static_argnums=(1, 2))
Q_TABLE = jax.jit(planning.q_table, static_argnums=(1, 2))


def _random_model(seed, hv: bool, dtype):
    r = np.random.default_rng(seed)
    cpts = []
    for k in (5, 11, 2, 2):
        t = r.dirichlet(np.full(k, 0.5), size=(k, 5, 11, 2))  # [x, sf, sa, h, x'], columns sum to 1 in float64
        cpts.append(jnp.asarray(np.moveaxis(t, -1, 0), dtype))
    p = r.uniform(0.1, 0.9, (5, 11, 2, 2)) if hv else np.zeros((5, 11, 2, 2))
    return ddn.DDN(tuple(cpts), jnp.asarray(p, dtype), jnp.ones(4, bool), jnp.full(4, hv))


def test_horizon_one_is_the_meu_policy_bit_for_bit():
    for model in (ddn.paper_prior(), _random_model(0, True, jnp.float32)):
        a, b = POLICY(model, W, 1), jax.jit(ddn.policy_of)(model)
        np.testing.assert_array_equal(np.asarray(a.action), np.asarray(b.action))
        np.testing.assert_array_equal(np.asarray(a.meu), np.asarray(b.meu))
        q, eu = Q_TABLE(model, W, 1)
        np.testing.assert_array_equal(np.asarray(q), np.asarray(eu))
        for x in [(0, 0, 0, 0), (2, 5, 1, 0), (4, 10, 1, 1)]:
            action, meu = ddn.select_action(model, jnp.asarray(x))
            np.testing.assert_array_equal(np.asarray(a.action[x]), np.asarray(action))
            assert np.asarray(a.meu[x]) == np.asarray(meu)


@pytest.mark.parametrize("hv", [False, True])
def test_horizon_equals_numpy_value_iteration_on_the_materialised_transition(hv):
    """float64 Q_H of the factorised backups equals value iteration over P[220, 55, 220] built state by
    state and action by action (numpy_reference); the action is argmax Q_H and meu is EU_1 there."""
    horizon, gamma = 5, 0.9
    with jax.enable_x64(True):
        model = _random_model(1 + hv, hv, jnp.float64)
        q, eu = Q_TABLE(model, W, horizon, gamma)
        pol = POLICY(model, W, horizon, gamma)
        q, eu = np.asarray(q).reshape(220, 55), np.asarray(eu).reshape(220, 55)
        action = np.asarray(pol.action).reshape(220, 2)
        meu = np.asarray(pol.meu).reshape(220)
        # the HV matters: the same CPTs without it give another policy
        no_hv = np.asarray(POLICY(model._replace(hv=jnp.zeros_like(model.hv)), W, horizon, gamma).action)
    q_ref, eu_ref, a_ref = ref.value_iteration(model, horizon, gamma)
    np.testing.assert_allclose(q, q_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(eu, eu_ref, rtol=0, atol=1e-9)
    flat = action[:, 0] * 11 + action[:, 1]
    gap = np.sort(q_ref, axis=1)[:, -1] - np.sort(q_ref, axis=1)[:, -2]
    np.testing.assert_array_equal(flat[gap > 1e-6], a_ref[gap > 1e-6])
    np.testing.assert_allclose(meu, eu_ref[np.arange(220), flat], atol=1e-9)
    assert not np.array_equal(a_ref, np.argmax(eu_ref, axis=1))  # planning changes decisions here
    assert np.array_equal(no_hv.reshape(220, 2), action) != hv


def test_float32_backups_agree_with_float64():
    model = _random_model(3, True, jnp.float32)
    q32 = np.asarray(Q_TABLE(model, W, 10, 0.9)[0])
    with jax.enable_x64(True):
        m64 = jax.tree.map(lambda a: a.astype(jnp.float64) if a.dtype == jnp.float32 else a, model)
        q64 = np.asarray(Q_TABLE(m64, W, 10, 0.9)[0])
    np.testing.assert_allclose(q32, q64, rtol=1e-5, atol=1e-4)


SIDE = (0, 10)  # the side step of the hand-made model


def _detour_model():
    """A deterministic model at the paper's utility: the side step (sf=0, sa=10) walks D through
    2 -> 3 -> 4 -> 0 (going around costs distance first: utilities -4, -6, -8, then 0), every other
    action keeps D; HA = 5, BT = 0 and TVF = 0 never change. From D = 2 the goal D = 0 needs three
    side steps, the first two of which make the immediate utility worse."""
    t_d = np.zeros((5, 5, 5, 11))
    t_d[np.arange(5), np.arange(5)] = 1.0
    t_d[:, :, SIDE[0], SIDE[1]] = 0.0
    for j, k in ((0, 0), (1, 1), (2, 3), (3, 4), (4, 0)):
        t_d[k, j, SIDE[0], SIDE[1]] = 1.0
    t_ha = np.zeros((11, 11, 5, 11))
    t_ha[np.arange(11), np.arange(11)] = 1.0
    t_bt, t_tvf = np.zeros((2, 2, 5, 11)), np.zeros((2, 2, 5, 11))
    t_bt[0], t_tvf[0] = 1.0, 1.0
    cpts = tuple(jnp.asarray(np.repeat(t[..., None], 2, -1), jnp.float32) for t in (t_d, t_ha, t_bt, t_tvf))
    model = ddn.DDN(cpts, jnp.zeros((5, 11, 2, 2)), jnp.zeros(4, bool), jnp.zeros(4, bool))
    ddn.check_ddn(model)
    return model, t_d


def test_a_goal_three_side_steps_away_needs_horizon_four():
    model, t_d = _detour_model()
    gamma = 0.95
    for horizon in (1, 2, 3):
        pol = POLICY(model, W, horizon, gamma)
        assert tuple(np.asarray(pol.action[2, 5, 0, 0])) != SIDE, horizon
    pol = POLICY(model, W, 4, gamma)
    d, path = 2, []
    for _ in range(4):  # follow the H = 4 policy (receding horizon, the same table every step)
        a = tuple(int(v) for v in np.asarray(pol.action[d, 5, 0, 0]))
        path.append(a)
        d = int(np.argmax(t_d[:, d, a[0], a[1]]))
    assert path[:3] == [SIDE] * 3 and d == 0 and path[3] != SIDE
    # meu stays the one-step prediction: EU_1 of the side step at D = 2 is -6 minus its energy.
    assert float(pol.meu[2, 5, 0, 0]) == pytest.approx(-6.0 - (2 + 0.1 * np.sqrt(5)), abs=1e-5)


def test_vmap_over_models_equals_per_model():
    models = [_random_model(s, True, jnp.float32) for s in range(3)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *models)
    batched = jax.jit(jax.vmap(lambda m: planning.policy_of(m, W, 3, 0.8)))(stacked)
    for i, m in enumerate(models):
        one = POLICY(m, W, 3, 0.8)
        np.testing.assert_array_equal(np.asarray(batched.action[i]), np.asarray(one.action))
        np.testing.assert_allclose(np.asarray(batched.meu[i]), np.asarray(one.meu), rtol=1e-6)


def test_phase2_run_follows_the_planned_policy_and_scores_against_eu1():
    cfg = load_config(overrides={"experiment.n_seeds": 32, "experiment.t_max": 60, "experiment.max_epochs": 2,
                                 "output.trace_seeds": 4, "agent.horizon": 5, "agent.gamma": 0.9,
                                 "experiment.control": "none"})
    static, phase, spec = params.phase2_inputs(cfg)
    assert static.horizon == 5 and float(phase.gamma) == pytest.approx(0.9)
    prior = params.paper_prior(cfg)
    batch = experiment.run_phase2(static, phase, spec, prior=prior)
    tr = batch.traces  # [4, epochs, t_max, ...]
    pol = POLICY(prior, W, 5, 0.9)
    act = np.asarray(tr.active[:, 0])
    x, a = np.asarray(tr.x[:, 0])[act], np.asarray(tr.action[:, 0])[act]
    np.testing.assert_array_equal(a, np.asarray(pol.action)[tuple(x.T)])
    eu = np.stack([np.asarray(ddn.expected_utility(prior, jnp.asarray(xi))) for xi in x])
    np.testing.assert_allclose(np.asarray(tr.meu[:, 0])[act], eu[np.arange(len(x)), a[:, 0], a[:, 1]], atol=1e-5)
    meu_one_step = eu.reshape(len(x), -1).max(axis=1)
    assert np.any(np.asarray(tr.meu[:, 0])[act] < meu_one_step - 1e-3)  # it does not choose by MEU
    for leaf in jax.tree.leaves(batch.summary):
        arr = np.asarray(leaf)
        if arr.dtype.kind == "f":
            assert np.isfinite(arr).all()


def test_init_carry_needs_the_planned_policy():
    static = params.phase2_static(load_config(overrides={"agent.horizon": 3}))
    with pytest.raises(ValueError, match="horizon"):
        epoch.init_carry(ddn.paper_prior(), static)


@pytest.mark.parametrize("key, value", [("agent.horizon", 0), ("agent.horizon", 101), ("agent.horizon", 2.5),
                                        ("agent.gamma", 1.5), ("agent.gamma", -0.1)])
def test_horizon_and_gamma_are_validated(key, value):
    with pytest.raises(ConfigError) as err:
        load_config(overrides={key: value})
    assert key in str(err.value) and "\n" not in str(err.value)


def test_the_policy_after_a_fit_is_the_planned_policy_of_the_fitted_model():
    """epoch.fit_epoch (the hook after EM) carries planning.policy_of(fitted model, H, gamma)."""
    cfg = load_config(overrides={"experiment.t_max": 20, "experiment.max_epochs": 2, "agent.horizon": 3,
                                 "agent.gamma": 0.8})
    static, phase, _ = params.phase2_inputs(cfg)
    prior = params.paper_prior(cfg)
    agent = rollout.agent_of(prior, phase.rollout, POLICY(prior, W, 3, 0.8))
    carry = epoch.init_carry(prior, static, phase.rollout, agent)
    r = np.random.default_rng(0)
    n = static.n_data
    x = np.stack([r.integers(1, 4, n), r.integers(0, 11, n), r.integers(0, 2, n), np.zeros(n, int)], 1)
    xn = x.copy()
    xn[:, 2] = 1  # the fence: BT' = 1 after every step
    a = np.stack([r.integers(0, 5, n), r.integers(0, 11, n)], 1)
    data = em.Transitions(jnp.asarray(x, jnp.int32), jnp.asarray(xn, jnp.int32),
                                     jnp.asarray(a, jnp.int32), jnp.full(n, 0.99), jnp.asarray(-10.0 - r.random(n)),
                                     jnp.ones(n, bool), jnp.asarray(np.arange(n) % 20 == 0))
    mask = jnp.array([True, False, True, False])
    visits = em.visit_counts(data)
    pending = epoch.Pending(jax.random.PRNGKey(1), jnp.array(True), jnp.array(True), jnp.array(True), mask,
                                 jnp.array(True), data, visits)
    fit = jax.jit(lambda c, p, d: epoch.fit_epoch(c, p, d, prior, phase, static, jnp.int32(0)))(carry, pending, data)
    want = POLICY(fit.model, W, 3, 0.8)
    np.testing.assert_array_equal(np.asarray(fit.agent.policy.action), np.asarray(want.action))
    np.testing.assert_allclose(np.asarray(fit.agent.policy.meu), np.asarray(want.meu), rtol=1e-6)
    meu_policy = jax.jit(ddn.policy_of)(fit.model)
    assert not np.array_equal(np.asarray(meu_policy.action), np.asarray(want.action))
