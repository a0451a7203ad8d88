"""The engine against the plain NumPy reference (acslwl_jax/reference/numpy_reference.py), in float64.

On 256 random reachable states (agent centre in the arena, outside the fence) and a random DDN with
an active hidden variable (and the paper prior without one): the same observation categories, MEU
actions and values, the same environment step (positions, bumps) for random actions, and the same
surprises (C_S and s per variable, utility, C_U, IP_HV, p-values). Hard weighted EM: the reference
agrees with the engine and with its literal loop (numpy_reference.fit_hard).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax.engine import rollout
from acslwl_jax.model import ddn, em, env, spaces
from acslwl_jax.reference import numpy_reference as ref

N_STATES = 256
CARDS = (5, 11, 2, 2)
WORLD = ref.World()


def random_model(seed):
    """Random column-stochastic CPTs with distinct h slices and a random P(HV=1 | x), float64."""
    rng = np.random.default_rng(seed)
    cpts = []
    for n in CARDS:
        cols = rng.gamma(0.7, size=(n, 5, 11, 2, n)) + 1e-3
        cpts.append(np.moveaxis(cols / cols.sum(-1, keepdims=True), -1, 0))
    return ref.Model(tuple(cpts), rng.uniform(0.05, 0.95, size=CARDS))


def prior_model():
    with jax.enable_x64(True):
        return ref.as_model(ddn.paper_prior(dtype=jnp.float64))


def reachable_positions(rng, n):
    """Half uniform over the arena, half in the strip left of the fence; none inside a spike box."""
    r = WORLD.agent_side / 2
    lo = WORLD.spikes[:, :2].min(0) - r
    hi = WORLD.spikes[:, 2:].max(0) + r
    out = []
    while len(out) < n:
        if len(out) % 2:
            p = rng.uniform([0, 0], [WORLD.width, WORLD.height])
        else:
            p = rng.uniform([2.0, 0.0], [lo[0], WORLD.height])
        if not np.all((p > lo) & (p < hi)):
            out.append(p)
    return np.array(out)


def to_ddn(model):
    """The reference model as an engine DDN (float64, every variable a parent and a child)."""
    return ddn.DDN(cpts=tuple(jnp.asarray(t, jnp.float64) for t in model.cpts),
                   hv=jnp.asarray(model.hv, jnp.float64),
                   parents=jnp.ones(4, bool), children=jnp.ones(4, bool))


def engine_pass(model, pos, value, action):
    """Engine, float64: categories, EU/MEU, one env step, surprises of the chosen action."""
    with jax.enable_x64(True):
        m = to_ddn(model)
        params = rollout.make_rollout_params(env.EnvParams())
        ep = params.env

        def state(p):
            return env.EnvState(p, jnp.zeros((), jnp.int32), jnp.zeros((), bool),
                                jnp.zeros((), jnp.int32))

        def one(p, v, a):
            x = spaces.discretize_observation(env.observe(state(p), ep), ep)
            eu = ddn.expected_utility(m, x)
            a_star, meu = ddn.select_action(m, x)
            new, info = env.step(jax.random.PRNGKey(0), state(p), v, ep)
            x_next = spaces.discretize_observation(env.observe(new, ep), ep)
            stats = rollout.step_surprises(m, x, a, x_next, meu, params)
            return dict(x=x, eu=eu, action=a_star, meu=meu, pos_next=new.pos, bumped=info.bumped,
                        x_next=x_next, **stats._asdict())

        out = jax.jit(jax.vmap(one))(jnp.asarray(pos), jnp.asarray(value), jnp.asarray(action))
        assert out["meu"].dtype == jnp.float64
        return jax.tree.map(np.asarray, out)


@pytest.fixture(scope="module", params=["random_hv", "paper_prior"])
def case(request):
    model = random_model(11) if request.param == "random_hv" else prior_model()
    rng = np.random.default_rng(5)
    pos = reachable_positions(rng, N_STATES)
    # Reference first: x and the MEU action at every state.
    x_ref = np.array([ref.discretize(ref.observe(p, WORLD), WORLD) for p in pos])
    eu_ref = np.array([ref.expected_utility(model, x) for x in x_ref])
    act_ref = np.array([ref.select_action(model, x)[:2] for x in x_ref])
    # A random action (for the env step) ... and the MEU action's continuous value (surprises).
    rand_act = np.stack([rng.integers(0, 5, N_STATES), rng.integers(0, 11, N_STATES)], 1)
    rand_val = np.array([ref.draw_action_value(rng, *a) for a in rand_act])
    meu_val = np.array([ref.draw_action_value(rng, *a) for a in act_ref])
    eng_rand = engine_pass(model, pos, rand_val, rand_act)
    eng_meu = engine_pass(model, pos, meu_val, act_ref)
    return dict(model=model, pos=pos, x=x_ref, eu=eu_ref, action=act_ref, rand_act=rand_act,
                rand_val=rand_val, meu_val=meu_val, eng_rand=eng_rand, eng_meu=eng_meu,
                kind=request.param)


def test_observation_categories(case):
    np.testing.assert_array_equal(case["eng_meu"]["x"], case["x"])
    # The sample covers both tactile values and several depth / heading bins.
    assert set(case["x"][:, 2]) == {0, 1}
    assert len(set(case["x"][:, 0])) >= 3 and len(set(case["x"][:, 1])) >= 5


def test_meu_actions_and_values(case):
    eng = case["eng_meu"]
    np.testing.assert_allclose(eng["eu"], case["eu"], rtol=1e-12, atol=1e-12)
    flat = case["eu"].reshape(N_STATES, -1)
    meu_ref = flat.max(1)
    np.testing.assert_allclose(eng["meu"], meu_ref, rtol=1e-12, atol=1e-12)
    # Same action wherever the best action is not tied (within 1e-9) with another one.
    second = np.sort(flat, axis=1)[:, -2]
    clear = meu_ref - second > 1e-9
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(eng["action"][clear], case["action"][clear])
    # Wherever there is a near tie the engine's action is still (numerically) optimal.
    chosen = flat[np.arange(N_STATES), eng["action"][:, 0] * 11 + eng["action"][:, 1]]
    np.testing.assert_allclose(chosen, meu_ref, atol=1e-9)


@pytest.mark.parametrize("which", ["rand", "meu"])
def test_env_step(case, which):
    value = case["rand_val"] if which == "rand" else case["meu_val"]
    eng = case["eng_rand"] if which == "rand" else case["eng_meu"]
    out = [ref.env_step(p, v, WORLD) for p, v in zip(case["pos"], value, strict=True)]
    pos_next = np.array([o[0] for o in out])
    bumped = np.array([o[1] for o in out])
    np.testing.assert_allclose(eng["pos_next"], pos_next, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(eng["bumped"], bumped)
    if which == "rand":
        assert 0.05 < bumped.mean() < 0.95, "the sample exercises BarrierImpact"
    x_next = np.array([ref.discretize(ref.observe(p, WORLD), WORLD) for p in pos_next])
    np.testing.assert_array_equal(eng["x_next"], x_next)


@pytest.mark.parametrize("which", ["rand", "meu"])
def test_surprises(case, which):
    model = case["model"]
    act = case["rand_act"] if which == "rand" else case["action"]
    eng = case["eng_rand"] if which == "rand" else case["eng_meu"]
    for k in range(N_STATES):
        x, x_next = case["x"][k], eng["x_next"][k]
        meu = case["eu"][k].max()
        r = ref.step_surprises(model, x, act[k, 0], act[k, 1], x_next, meu)
        np.testing.assert_allclose(eng["utility"][k], r["utility"], rtol=1e-12)
        np.testing.assert_allclose(eng["c_s"][k], r["c_s"], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(eng["s"][k], r["s"], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(eng["c_u"][k], r["c_u"], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(eng["ip_hv"][k], r["ip_hv"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(eng["p_value"][k], r["p_value"], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(eng["reject"][k], r["reject"])
        assert bool(eng["latent"][k]) == r["latent"]
    assert (np.abs(eng["c_u"]) > 0).mean() > 0.5


def test_reference_rollout_runs_and_is_finite():
    steps = ref.run_seeds(random_model(3), 2, 20, seed=1)
    for seed in steps:
        assert 1 <= len(seed) <= 20
        for s in seed:
            assert np.isfinite([s["meu"], s["c_u"], s["ip_hv"], *s["c_s"], *s["pos_next"]]).all()
            assert 0 <= s["pos_next"][0] <= 10 and 0 <= s["pos_next"][1] <= 15


# ------------------------------------------------------------------------------------------
# Algorithm 1
# ------------------------------------------------------------------------------------------


def _epoch_data(seed, t_max=100):
    """One reference epoch with the paper prior, as Transitions-like arrays (padded to t_max)."""
    steps = ref.run_seeds(prior_model(), 1, t_max, seed=seed)[0]
    n = len(steps)
    d = dict(x=np.zeros((t_max, 4), np.int64), x_next=np.zeros((t_max, 4), np.int64),
             action=np.zeros((t_max, 2), np.int64), ip_hv=np.zeros(t_max), utility=np.zeros(t_max),
             valid=np.zeros(t_max, bool), first=np.zeros(t_max, bool))
    for i, s in enumerate(steps):
        d["x"][i], d["x_next"][i], d["action"][i] = s["x"], s["x_next"], s["action"]
        d["ip_hv"][i], d["utility"][i] = s["ip_hv"], s["utility"]
    d["valid"][:n] = True
    d["first"][0] = True
    return d


@pytest.mark.parametrize("parents,children,kappa", [
    ([True, False, True, False], [True, False, True, False], 1.0),
    ([True, True, True, True], [True, True, True, True], 0.1),
])
def test_em_matches_engine_and_literal_loop(parents, children, kappa):

    prior0 = [t[..., 0] for t in prior_model().cpts]
    d = _epoch_data(seed=2)
    d["ip_hv"][::7] = 0.9  # make sure that E-step 0 imputes some HV = 1
    out = ref.em_fit_hard(prior0, d["x"], d["x_next"], d["action"], d["ip_hv"], d["utility"],
                          d["valid"], d["first"], parents, children, kappa, 1e-9, max_iters=50)
    assert out["iterations"] >= 1
    lit = ref.fit_hard(prior0, d["x"], d["x_next"], d["action"], d["ip_hv"],
                                d["utility"], d["valid"], d["first"], parents, children, kappa,
                                1e-9, max_iters=50)
    assert lit["iterations"] == out["iterations"]
    np.testing.assert_allclose(out["hv"], lit["hv"][-1], atol=1e-12)
    for a, b in zip(out["cpts"], lit["cpts"][-1], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    with jax.enable_x64(True):
        prior = ddn.paper_prior(dtype=jnp.float64)
        data = em.Transitions(
            x=jnp.asarray(d["x"], jnp.int32), x_next=jnp.asarray(d["x_next"], jnp.int32),
            action=jnp.asarray(d["action"], jnp.int32), ip_hv=jnp.asarray(d["ip_hv"]),
            utility=jnp.asarray(d["utility"]), valid=jnp.asarray(d["valid"]),
            first=jnp.asarray(d["first"]))
        params = em.EMParams(jnp.asarray(kappa), jnp.asarray(1e-9))
        fit = jax.jit(em.fit_hard, static_argnames=("init", "max_iters"))
        model, res = fit(jax.random.PRNGKey(0), prior, data, jnp.asarray(parents),
                         jnp.asarray(children), params, max_iters=50)
        assert int(res.iterations) == out["iterations"]
        np.testing.assert_allclose(np.asarray(model.hv), out["hv"], atol=1e-12)
        for a, b in zip(model.cpts, out["cpts"], strict=True):
            np.testing.assert_allclose(np.asarray(a), b, atol=1e-12)
        np.testing.assert_allclose(float(res.final_loglik), out["loglik"], rtol=1e-10)
