"""An HV of cardinality 3 (``em.hv_card``, issue 24): the DDN layout, the K-valued hard EM against NumPy
counts and an independent NumPy loop, and a small run of the engine."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.model import ddn, em, em_card
from acslwl_jax.output import stream
from acslwl_jax.vocab import N_SA, N_SF, OBS_CARDS

K = 3
PRIOR2 = ddn.paper_prior()
PRIOR3 = ddn.paper_prior(hv_card=K)
BT_D = jnp.array([True, False, True, False])  # the XM structure {D, BT}


def _hand_made(n=40, seed=3):
    """A hand-made data set: random states, actions and outcomes; IP_HV spread over [0, 1]; the last
    four rows invalid, a new epoch at row 20."""
    rng = np.random.default_rng(seed)
    x = np.stack([rng.integers(0, c, n) for c in OBS_CARDS], axis=1)
    xn = np.stack([rng.integers(0, c, n) for c in OBS_CARDS], axis=1)
    a = np.stack([rng.integers(0, N_SF, n), rng.integers(0, N_SA, n)], axis=1)
    ip = rng.uniform(0.0, 1.0, n)
    u = rng.integers(-13, 11, n).astype(float)
    valid = np.arange(n) < n - 4
    first = np.zeros(n, bool)
    first[[0, 20]] = True
    return em.Transitions(jnp.asarray(x, jnp.int32), jnp.asarray(xn, jnp.int32), jnp.asarray(a, jnp.int32),
                          jnp.asarray(ip, jnp.float32), jnp.asarray(u, jnp.float32), jnp.asarray(valid),
                          jnp.asarray(first))


def _np_m_step(data, w, z, mask, kappa, update_hv0=False, mle=False):
    """The M-step of em_card's docstring by explicit loops over transitions (NumPy, float64)."""
    x, xn, a = (np.asarray(v) for v in (data.x, data.x_next, data.action))
    w, z, mask = np.asarray(w, np.float64), np.asarray(z), np.asarray(mask)
    pa = np.flatnonzero(mask)
    n_hv = {}
    for i in range(len(w)):
        key = tuple(x[i, pa])
        n_hv.setdefault(key, np.zeros(K))[z[i]] += w[i]
    hv = np.zeros(OBS_CARDS + (K - 1,))
    for idx in np.ndindex(*OBS_CARDS):
        n = n_hv.get(tuple(np.asarray(idx)[pa]), np.zeros(K))
        hk = 0.0 if mle else kappa
        theta = (n + hk / K) / (n.sum() + hk) if n.sum() > 0 else np.full(K, 1.0 / K)
        hv[idx] = theta[1:]
    cpts = []
    for c, card in enumerate(OBS_CARDS):
        t0 = np.asarray(PRIOR2.cpts[c][..., 0], np.float64)
        table = np.repeat(t0[..., None], K, axis=-1)
        if mask[c]:
            counts = np.zeros((card, card, N_SF, N_SA, K))
            for i in range(len(w)):
                counts[xn[i, c], x[i, c], a[i, 0], a[i, 1], z[i]] += w[i]
            for h in range(0 if update_hv0 else 1, K):
                col = counts[..., h].sum(axis=0, keepdims=True)
                learned = (counts[..., h] + kappa * t0) / np.where(col > 0, col + kappa, 1.0)
                table[..., h] = np.where(col > 0, learned, t0)
        cpts.append(table)
    return hv, cpts


def _np_scores(hv, cpts, data, mask):
    x, xn, a = (np.asarray(v) for v in (data.x, data.x_next, data.action))
    s = np.zeros((len(x), K))
    for i in range(len(x)):
        p = hv[tuple(x[i])]
        s[i] = np.log(np.maximum(np.concatenate([[1.0 - p.sum()], p]), 1e-12))
        for c in np.flatnonzero(mask):
            s[i] += np.log(np.maximum(cpts[c][xn[i, c], x[i, c], a[i, 0], a[i, 1]], 1e-12))
    return s


def test_initial_assignment_grades_the_influence():
    ip = jnp.array([0.2, 0.5, 0.51, 0.75, 0.76, 1.0, 0.9])
    valid = jnp.array([True] * 6 + [False])
    z = em_card.initial_assignment(jax.random.PRNGKey(0), ip, valid, K)
    np.testing.assert_array_equal(np.asarray(z), [0, 0, 1, 1, 2, 2, 0])
    # K = 2: SPEC §5's rule, HV = 1 iff IP_HV > 0.5
    np.testing.assert_array_equal(np.asarray(em_card.initial_assignment(None, ip, valid, 2)),
                                  np.asarray(em.initial_assignment(None, ip, valid)))
    s = em_card.initial_assignment(jax.random.PRNGKey(1), jnp.full(4000, 0.5), jnp.ones(4000, bool), K, "sample")
    share = np.bincount(np.asarray(s), minlength=K) / 4000
    np.testing.assert_allclose(share, [0.5, 0.25, 0.25], atol=0.03)


@pytest.mark.parametrize("update_hv0,mle", [(False, False), (True, False), (False, True)])
def test_m_step_equals_numpy_counts(update_hv0, mle):
    data = _hand_made()
    w = em.transition_weights(data.utility, data.valid, data.first)
    z = em_card.initial_assignment(None, data.ip_hv, data.valid, K)
    assert set(np.unique(np.asarray(z)[np.asarray(data.valid)])) == {0, 1, 2}
    got = em_card.m_step(PRIOR3, data, w, z, BT_D, BT_D, 1.0, update_hv0, "mle" if mle else "map")
    hv, cpts = _np_m_step(data, w, z, np.asarray(BT_D), 1.0, update_hv0, mle)
    assert got.hv.shape == OBS_CARDS + (K - 1,)
    np.testing.assert_allclose(np.asarray(got.hv), hv, rtol=1e-6, atol=1e-7)
    for c in range(4):
        np.testing.assert_allclose(np.asarray(got.cpts[c]), cpts[c], rtol=1e-6, atol=1e-7)
    ddn.check_ddn(got)


def test_fit_equals_an_independent_numpy_loop():
    data = _hand_made(n=60, seed=7)
    params = em.EMParams(jnp.float32(1.0), jnp.float32(1e-6))
    model, result = jax.jit(lambda d: em_card.fit_hard(None, PRIOR3, d, BT_D, BT_D, params))(data)
    # NumPy: E-step 0, M-step, then E/M until the largest change is <= tol
    w = np.asarray(em.transition_weights(data.utility, data.valid, data.first), np.float64)
    valid = np.asarray(data.valid)
    z = np.asarray(em_card.initial_assignment(None, data.ip_hv, data.valid, K))
    hv, cpts = _np_m_step(data, w, z, np.asarray(BT_D), 1.0)
    iterations = 0
    for _ in range(100):
        z = np.where(valid, np.argmax(_np_scores(hv, cpts, data, np.asarray(BT_D)), axis=1), 0)
        hv_new, cpts_new = _np_m_step(data, w, z, np.asarray(BT_D), 1.0)
        change = max(np.abs(hv_new - hv).max(), *(np.abs(a - b).max() for a, b in zip(cpts_new, cpts, strict=True)))
        hv, cpts, iterations = hv_new, cpts_new, iterations + 1
        if change <= 1e-6:
            break
    assert int(result.iterations) == iterations
    np.testing.assert_array_equal(np.asarray(result.hv_assign), z)
    np.testing.assert_allclose(np.asarray(model.hv), hv, rtol=1e-5, atol=1e-6)
    for c in range(4):
        np.testing.assert_allclose(np.asarray(model.cpts[c]), cpts[c], rtol=1e-5, atol=1e-6)
    assert bool(result.converged) and np.isfinite(float(result.marginal_loglik))


def test_k3_reduces_to_the_binary_fit_when_every_influence_is_graded_alike():
    """IP_HV in {<= 0.5, > 0.75} only: E-step 0 uses HV values 0 and 2. With K = 2 the same data give
    the binary model; the K = 3 fit's value 2 must be the binary HV = 1 while value 1 stays unused."""
    data = _hand_made(n=60, seed=11)
    ip = jnp.where(data.ip_hv > 0.5, 0.9, 0.1)
    data = data._replace(ip_hv=ip)
    params = em.EMParams(jnp.float32(1.0), jnp.float32(1e-6))
    m2, r2 = em.fit_hard(None, PRIOR2, data, BT_D, BT_D, params)
    m3, r3 = em_card.fit_hard(None, PRIOR3, data, BT_D, BT_D, params)
    z3 = np.asarray(r3.hv_assign)
    assert not np.any(z3 == 1)
    np.testing.assert_array_equal(z3 == 2, np.asarray(r2.hv_assign) == 1)
    for c in (0, 2):
        np.testing.assert_allclose(np.asarray(m3.cpts[c][..., 2]), np.asarray(m2.cpts[c][..., 1]), atol=1e-6)
        np.testing.assert_allclose(np.asarray(m3.cpts[c][..., 1]), np.asarray(m2.cpts[c][..., 0]), atol=1e-6)


def test_k3_model_with_an_unused_value_predicts_as_the_binary_model():
    """A K = 3 DDN whose value 2 has probability 0 gives the binary model's EU, policy and predictive."""
    rng = np.random.default_rng(0)
    hv1 = jnp.asarray(rng.uniform(0, 1, OBS_CARDS), jnp.float32)
    cpts2 = tuple(t.at[..., 1].set(jnp.roll(t[..., 0], 1, axis=0)) for t in PRIOR2.cpts)
    m2 = PRIOR2._replace(cpts=cpts2, hv=hv1, parents=jnp.ones(4, bool), children=jnp.ones(4, bool))
    cpts3 = tuple(jnp.concatenate([t, jnp.flip(t[..., :1], axis=0)], axis=-1) for t in cpts2)
    m3 = m2._replace(cpts=cpts3, hv=jnp.stack([hv1, jnp.zeros_like(hv1)], axis=-1))
    ddn.check_ddn(m3)
    p2, p3 = ddn.policy_of(m2), ddn.policy_of(m3)
    np.testing.assert_array_equal(np.asarray(p2.action), np.asarray(p3.action))
    np.testing.assert_allclose(np.asarray(p2.meu), np.asarray(p3.meu), atol=1e-5)
    x, act = jnp.array([2, 4, 1, 0]), jnp.array([3, 7])
    for a, b in zip(ddn.predictive(m2, x, act), ddn.predictive(m3, x, act), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    np.testing.assert_allclose(np.asarray(ddn.predictive_joint(m2, x, act)),
                               np.asarray(ddn.predictive_joint(m3, x, act)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(ddn.active_probability(m3)), np.asarray(hv1))


def test_with_hv_card_and_the_checks():
    assert ddn.with_hv_card(PRIOR2, 2) is PRIOR2
    assert ddn.hv_card(PRIOR3) == K and PRIOR3.hv.shape == OBS_CARDS + (K - 1,)
    for t2, t3 in zip(PRIOR2.cpts, PRIOR3.cpts, strict=True):
        np.testing.assert_array_equal(np.asarray(t3), np.repeat(np.asarray(t2[..., :1]), K, axis=-1))
    with pytest.raises(ValueError, match="em.hv_card"):
        ddn.with_hv_card(PRIOR2, 5)
    assert ddn.hv_card(ddn.with_hv_card(PRIOR2, ddn.TWO_HV_CARD)) == 4  # the slots of two binary HVs
    bad = PRIOR3._replace(hv=jnp.full(OBS_CARDS + (2,), 0.6))
    with pytest.raises(ValueError, match="sums to more than 1"):
        ddn.check_ddn(bad)
    with pytest.raises(ValueError, match="em_card"):
        em.fit(None, PRIOR3, _hand_made(), BT_D, BT_D, em.EMParams(1.0, 1e-6))


def test_binary_bt_weighs_the_values_by_their_share_of_the_data():
    rng = np.random.default_rng(2)
    bt = rng.uniform(0, 1, (2, 2, 2, 5, 11, K))
    hv_values = np.zeros((2, 5, 11, 2, 2, K - 1))
    hv_values[0, ..., 0], hv_values[0, ..., 1] = 0.2, 0.6  # seed 0: value 2 three times as likely
    visits = np.zeros((2, 5, 11, 2, 2))
    visits[0, 1, 2, 1, 0] = 4.0  # seed 1: nothing visited -> equal shares
    out = stream.binary_bt(bt, hv_values, visits)
    np.testing.assert_array_equal(out[..., 0], bt[..., 0])
    np.testing.assert_allclose(out[0, ..., 1], 0.25 * bt[0, ..., 1] + 0.75 * bt[0, ..., 2])
    np.testing.assert_allclose(out[1, ..., 1], 0.5 * bt[1, ..., 1] + 0.5 * bt[1, ..., 2])


@pytest.mark.parametrize("overrides,match", [
    ({"em.hv_card": 4}, "em.hv_card"),
    ({"em.hv_card": 3, "em.tying": "shared"}, "em.hv_card"),
    ({"em.hv_card": 3, "em.data": "posterior"}, "em.hv_card"),
    ({"em.hv_card": 3, "em.method": "gradient"}, "em.hv_card"),
])
def test_config_rejects_what_the_k_valued_em_does_not_build(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config(overrides=overrides)


def test_a_small_run_with_three_values():
    import acslwl_jax as ax

    r = ax.run(overrides=["experiment.n_seeds=8", "experiment.max_epochs=3", "experiment.t_max=60",
                          "em.hv_card=3", "output.trace_seeds=2"])
    c = r.cpts
    assert c["cpt_BT"].shape[-1] == K and c["hv_values"].shape == (8,) + OBS_CARDS + (K - 1,)
    np.testing.assert_allclose(c["hv"], c["hv_values"].sum(axis=-1), rtol=1e-6)
    assert c["cpt_BT_binary"].shape == (8, 2, 2, 5, 11, 2)
    for v in c.values():
        if np.asarray(v).dtype.kind == "f":
            assert np.all(np.isfinite(v))
    assert np.all(c["hv"] <= 1.0 + 1e-6) and np.all(c["hv"] >= 0.0)
    assert len(r.summary["claims"]) == 8
    c3 = next(c for c in r.summary["claims"] if c["id"] == 3)
    assert "P(HV!=0" in c3["name"] and "2/3" in c3["name"]  # what it tests with three values, not "> 0.5"
    assert r.steps["hv_prob"].between(0.0, 1.0 + 1e-6).all()
    da = r.cpt("hv_values")
    assert da.dims[-1] == "HV_value" and list(da.coords["HV_value"].values) == [1, 2]
    np.testing.assert_array_equal(da.sel(HV_value=2).values, c["hv_values"][..., 1])
