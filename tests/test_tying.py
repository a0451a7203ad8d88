"""em.tying (SPEC §5 "Beyond the paper"): the shared log-linear HV effect and the hierarchical blend.

- ``shared`` maximises its concave objective: equal to an independent float64 Newton maximisation of
  the same objective (closed-form gradient and Hessian written here, ``scipy.linalg.solve``);
- it generalises: data of one action move an untried action's HV = 1 column the same way
  (``none`` leaves it at the prior);
- ``hierarchical``: kappa -> 0 gives the per-action MLE where there are data, and the shared fit
  where there are none;
- ``none`` is bit-identical to the engine before tying existed (digests taken at b09cb49);
- the tied M-step is a function of the counts (posterior counts compose) and EM's outer loop ends on
  a fixed point of the tied M-step.
"""

from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.model import ddn, em, em_tying

BT = np.array([False, False, True, False])
BT_D = np.array([True, False, True, False])
M_STEP = jax.jit(em.m_step, static_argnames=("hv_estimator", "tying", "tie_steps"))


def _transitions(x, xn, a, ip=None, n_valid=None):
    n = len(x)
    ip = np.full(n, 0.9) if ip is None else ip
    valid = np.ones(n, bool) if n_valid is None else np.arange(n) < n_valid
    return em.Transitions(jnp.asarray(x, jnp.int32), jnp.asarray(xn, jnp.int32), jnp.asarray(a, jnp.int32),
                          jnp.asarray(ip, jnp.float32), jnp.zeros(n, jnp.float32), jnp.asarray(valid),
                          jnp.asarray(np.arange(n) == 0))


N = 120  # transitions of every hand-made data set (one shape: the jitted M-step compiles once)


def _hand_data(seed=0, n=N, actions=((2, 8), (0, 5), (4, 1)), p_block=0.85):
    """At the fence (BT = 1, D = 2): after the listed actions BT' = 1 with probability p_block;
    elsewhere BT' from the prior. D' = D or D - 1; HA, TVF arbitrary."""
    r = np.random.default_rng(seed)
    prior = [np.asarray(t[..., 0], np.float64) for t in ddn.paper_prior().cpts]
    a = np.array([actions[i] for i in r.integers(0, len(actions), n)])
    x = np.stack([np.full(n, 2), r.integers(0, 11, n), r.random(n) < 0.7, r.integers(0, 2, n)], 1).astype(int)
    p1 = np.where(x[:, 2] == 1, p_block, prior[2][1, 0, a[:, 0], a[:, 1]])
    xn = np.stack([x[:, 0] - (r.random(n) < 0.3), x[:, 1], r.random(n) < p1, x[:, 3]], 1).astype(int)
    return x, xn, a


def _counts_h1(x, xn, a, w, c, k):
    n = np.zeros((k, k, 5, 11))
    np.add.at(n, (xn[:, c], x[:, c], a[:, 0], a[:, 1]), w)
    return n


def _newton_shared(p0s, n1s, l2):
    """float64 maximiser of J(theta) = sum n1 (theta - log Z) - l2/2 ||theta||^2 (cells with P0 = 0
    left out), written independently of the engine: J separates over the children and the columns x
    of theta, and each column's block is maximised by Newton's method with the closed-form gradient
    ``sum_a (n1[:, x, a] - N[x, a] P1[:, x, a]) - l2 theta`` and Hessian
    ``-sum_a N[x, a] (diag P1 - P1 P1^T) - l2 I`` (``scipy.linalg.solve``), halving a step until J
    increases. Returns ``(theta, J(theta))``."""
    import scipy.linalg

    thetas, total = [], 0.0
    for p, n in zip(p0s, n1s, strict=True):
        n = np.where(p > 0, n, 0.0)
        k = p.shape[0]
        theta = np.zeros((k, k))
        for x in range(k):
            px, nx = p[:, x].reshape(k, -1), n[:, x].reshape(k, -1)  # [x', 55]
            col = nx.sum(0)

            def j(t, px=px, nx=nx, col=col):
                return float((nx * t[:, None]).sum() - (col * np.log((px * np.exp(t)[:, None]).sum(0))).sum()
                             - 0.5 * l2 * t @ t)

            t = np.zeros(k)
            for _ in range(100):
                e = px * np.exp(t - t.max())[:, None]
                p1 = e / e.sum(0)
                g = nx.sum(1) - (col * p1).sum(1) - l2 * t
                if np.abs(g).max() < 1e-12:
                    break
                outer = np.einsum("a,ia,ja->ij", col, p1, p1)
                h = outer - np.diag((col * p1).sum(1)) - l2 * np.eye(k)
                step = scipy.linalg.solve(h, g)
                size = 1.0
                while j(t - size * step) < j(t) and size > 1e-8:
                    size /= 2
                t = t - size * step
            theta[:, x] = t
            total += j(t)
        thetas.append(theta)
    return thetas, total


@pytest.mark.parametrize("l2", [1.0, 0.1])
def test_shared_equals_a_direct_maximisation_of_its_objective(l2):
    """fit_shared (float64) equals the Newton maximiser of the same concave objective, for all four
    children at once, including D outcomes the prior calls impossible (left out of J)."""
    x, xn, a = _hand_data(1, n=300)
    x[::7, 0], xn[::7, 0] = 1, 2  # D increases: P0 = 0, no offset can explain them
    w = np.random.default_rng(2).uniform(1, 4, len(x))
    with jax.enable_x64(True):
        prior = ddn.paper_prior(dtype=jnp.float64)
        p0s = tuple(t[..., 0] for t in prior.cpts)
        n1s = tuple(_counts_h1(x, xn, a, w, c, k) for c, k in enumerate((5, 11, 2, 2)))
        fit = jax.jit(em_tying.fit_shared, static_argnames="steps")(p0s, tuple(map(jnp.asarray, n1s)), l2,
                                                                    steps=200)
        ref_theta, ref_value = _newton_shared([np.asarray(p) for p in p0s], n1s, l2)
        cols = em_tying.shared_columns(p0s, fit.theta)
        ref_cols = em_tying.shared_columns(p0s, tuple(map(jnp.asarray, ref_theta)))
    for c in range(4):
        np.testing.assert_allclose(np.asarray(fit.theta[c]), ref_theta[c], atol=1e-6)
        np.testing.assert_allclose(np.asarray(cols[c]), np.asarray(ref_cols[c]), atol=1e-8)
        np.testing.assert_allclose(np.asarray(cols[c]).sum(0), 1.0, atol=1e-12)
    assert float(fit.objective) == pytest.approx(ref_value, rel=1e-10)
    assert float(fit.grad_norm) < 1e-8
    assert np.abs(ref_theta[2]).max() > 0.1  # the data do move theta (the test is not trivial)


def test_shared_float32_reaches_the_float64_optimum():
    """The engine's float32 fit with the default tie_steps gets within 1e-4 of the float64 columns."""
    x, xn, a = _hand_data(3, n=400)
    w = np.ones(len(x))
    n1s = tuple(_counts_h1(x, xn, a, w, c, k) for c, k in enumerate((5, 11, 2, 2)))
    prior = ddn.paper_prior()
    p0s = tuple(t[..., 0] for t in prior.cpts)
    fit = jax.jit(em_tying.fit_shared)(p0s, tuple(jnp.asarray(n, jnp.float32) for n in n1s), 1.0)
    ref_theta, _ = _newton_shared([np.asarray(p, np.float64) for p in p0s], n1s, 1.0)
    cols = em_tying.shared_columns(p0s, fit.theta)
    ref = em_tying.shared_columns(tuple(np.asarray(p, np.float64) for p in p0s), ref_theta)
    for c in range(4):
        np.testing.assert_allclose(np.asarray(cols[c]), ref[c], atol=1e-4)
    assert np.all(np.isfinite(np.asarray(fit.grad_norm))) and float(fit.grad_norm) < 1e-3


def test_no_data_gives_the_prior():
    prior = ddn.paper_prior()
    p0s = tuple(t[..., 0] for t in prior.cpts)
    fit = jax.jit(em_tying.fit_shared)(p0s, tuple(jnp.zeros_like(p) for p in p0s), 1.0)
    for c in range(4):
        assert not np.any(np.asarray(fit.theta[c]))
        np.testing.assert_allclose(np.asarray(em_tying.shared_columns(p0s, fit.theta)[c]), np.asarray(p0s[c]),
                                   rtol=1e-6, atol=1e-7)


def _m_step(data, tying, kappa=1.0, children=BT, extra=None, **kw):
    prior = ddn.paper_prior()
    w = em.transition_weights(data.utility, data.valid, data.first)
    z = jnp.asarray(data.valid, jnp.int32)  # every valid transition imputed HV = 1
    return M_STEP(prior, data, w, z, children, children, jnp.asarray(kappa), extra=extra, tying=tying, **kw)


def test_shared_generalises_to_an_untried_action():
    """Data of one action only (sf=2, sa=8) at BT = 1 showing BT' = 1 more often than the prior says:
    under ``shared`` every untried action's P(BT'=1 | BT=1, a, HV=1) rises above its prior, and its
    BT = 0 column too moves the way that action's data moved it; under ``none`` untried columns keep
    the prior."""
    x, xn, a = _hand_data(4, actions=((2, 8),), p_block=0.9)
    data = _transitions(x, xn, a)
    prior_bt = np.asarray(ddn.paper_prior().cpts[2][..., 0])
    shared = np.asarray(_m_step(data, "shared").cpts[2][..., 1])
    none = np.asarray(_m_step(data, "none").cpts[2][..., 1])
    tried = np.zeros((5, 11), bool)
    tried[2, 8] = True
    up_tried = shared[1, 1, 2, 8] - prior_bt[1, 1, 2, 8]
    assert up_tried > 0.1
    rise = shared[1, 1] - prior_bt[1, 1]  # [5, 11]: P(BT'=1 | BT=1, a, HV=1) - prior
    assert np.all(rise[~tried] > 0.02), rise
    np.testing.assert_array_equal(none[:, :, ~tried], prior_bt[:, :, ~tried])  # the paper: no transfer
    # The same offset for every action: the log-odds shift is identical across actions.
    logit = lambda p: np.log(p[1] / p[0])  # noqa: E731
    shift = logit(shared[:, 1]) - logit(prior_bt[:, 1])
    np.testing.assert_allclose(shift, shift[2, 8], atol=1e-4)


def test_hierarchical_kappa_to_zero_is_the_per_action_mle():
    x, xn, a = _hand_data(5)
    data = _transitions(x, xn, a)
    hier = _m_step(data, "hierarchical", kappa=1e-6, children=BT_D)
    shared = _m_step(data, "shared", children=BT_D)
    for c in (0, 2):  # the children
        n1 = _counts_h1(x, xn, a, np.ones(len(x)), c, (5, 11, 2, 2)[c])
        tot = n1.sum(0)
        has = tot > 0
        got = np.asarray(hier.cpts[c][..., 1])
        mle = n1 / np.where(has, tot, 1.0)
        np.testing.assert_allclose(got[:, has], mle[:, has], atol=1e-5)
        # columns without data: the shared fit, exactly
        np.testing.assert_array_equal(got[:, ~has], np.asarray(shared.cpts[c][..., 1])[:, ~has])
        assert has.any() and (~has).any()


def test_hierarchical_without_data_is_the_shared_fit_and_blends_between():
    x, xn, a = _hand_data(6)
    data = _transitions(x, xn, a)
    shared = _m_step(data, "shared", kappa=3.0)
    hier = _m_step(data, "hierarchical", kappa=3.0)
    n1 = _counts_h1(x, xn, a, np.ones(len(x)), 2, 2)
    tot = n1.sum(0)
    s = np.asarray(shared.cpts[2][..., 1])
    h = np.asarray(hier.cpts[2][..., 1])
    np.testing.assert_array_equal(h[:, tot == 0], s[:, tot == 0])
    want = (n1 + 3.0 * s) / (tot + 3.0)
    np.testing.assert_allclose(h[:, tot > 0], want[:, tot > 0], rtol=1e-5)
    # No data at all: the shared fit, which is then the prior.
    empty = _transitions(x, xn, a, n_valid=0)
    for c in range(4):
        np.testing.assert_array_equal(np.asarray(_m_step(empty, "hierarchical").cpts[c]),
                                      np.asarray(_m_step(empty, "shared").cpts[c]))
    np.testing.assert_allclose(np.asarray(_m_step(empty, "shared").cpts[2]),
                               np.asarray(ddn.paper_prior().cpts[2]), atol=1e-6)


def test_tied_m_step_is_a_function_of_the_counts():
    """em.data=posterior composes: the previous fit's counts as ``extra`` give the same tied M-step
    as fitting both data sets at once (same imputation)."""
    x, xn, a = _hand_data(7)
    half = N // 2
    d1 = _transitions(x, xn, a, n_valid=half)  # the first half (the rest padding)
    d2 = _transitions(np.roll(x, -half, 0), np.roll(xn, -half, 0), np.roll(a, -half, 0), n_valid=half)
    both = _transitions(x, xn, a)
    both = both._replace(first=both.first.at[half].set(True))
    w2 = em.transition_weights(d2.utility, d2.valid, d2.first)
    extra = em.sufficient_counts(d2, w2, jnp.asarray(d2.valid, jnp.int32))
    for tying in ("shared", "hierarchical"):
        a1 = _m_step(d1, tying, children=BT_D, extra=extra)
        b = _m_step(both, tying, children=BT_D)
        for c in range(4):
            np.testing.assert_allclose(np.asarray(a1.cpts[c]), np.asarray(b.cpts[c]), atol=2e-6)


def test_fit_hard_ends_on_a_fixed_point_of_the_tied_m_step():
    """Hard EM stays the outer loop (vmapped over seeds): each seed's final model is the tied M-step of
    its final imputation, and the E-step under the final model keeps that imputation."""
    prior = ddn.paper_prior()
    datas = []
    for s in range(3):
        x, xn, a = _hand_data(10 + s)
        ip = np.random.default_rng(s).uniform(0.2, 1.0, len(x))
        datas.append(_transitions(x, xn, a, ip=ip))
    params = em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6), jnp.asarray(1.0), jnp.asarray(1.0))
    key = jax.random.PRNGKey(0)
    tying = "hierarchical"  # its M-step runs the shared fit too
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *datas)
    models, results = jax.jit(jax.vmap(lambda d: em.fit_hard(key, prior, d, BT_D, BT_D, params, tying=tying,
                                                             track_objective=False)))(stacked)
    assert np.all(np.asarray(results.converged)) and np.all(np.asarray(results.iterations) >= 1)
    for s, d in enumerate(datas):
        model = jax.tree.map(lambda a, s=s: a[s], models)
        z = results.hv_assign[s]
        w = em.transition_weights(d.utility, d.valid, d.first)
        again = M_STEP(prior, d, w, z, BT_D, BT_D, jnp.asarray(1.0), tying=tying)
        for c in range(4):
            np.testing.assert_allclose(np.asarray(again.cpts[c]), np.asarray(model.cpts[c]), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(em.e_step(model, d)), np.asarray(z))
        ddn.check_ddn(model)


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()


def _golden_data(seed, n=300):
    r = np.random.default_rng(seed)
    x = np.stack([r.integers(0, 5, n), r.integers(0, 11, n), r.integers(0, 2, n), r.integers(0, 2, n)], 1)
    xn = np.stack([np.clip(x[:, 0] + r.integers(-1, 2, n), 0, 4), np.clip(x[:, 1] + r.integers(-1, 2, n), 0, 10),
                   r.integers(0, 2, n), r.integers(0, 2, n)], 1)
    a = np.stack([r.integers(0, 5, n), r.choice([3, 5, 8], n)], 1)
    return em.Transitions(jnp.asarray(x, jnp.int32), jnp.asarray(xn, jnp.int32), jnp.asarray(a, jnp.int32),
                          jnp.asarray(r.random(n), jnp.float32),
                          jnp.asarray(np.round(r.uniform(-9, 3, n), 2), jnp.float32),
                          jnp.asarray(r.random(n) < 0.9), jnp.asarray(np.arange(n) % 100 == 0))


# SHA-256 of float32 fits and policy tables, CPU with the package's AVX pin: the policies of the two
# priors computed by the engine at b09cb49 (before em.tying and agent.horizon existed), the fits and
# their policies by the engine whose M-steps after the first add each distinct transition's summed
# weight (issue 21, 2026-12-24: another summation order than b09cb49's, so new fit digests; the
# policy of the hv0_mle fit kept its bits). tying=none and horizon=1 must reproduce them bit for bit.
# An intended change of the EM arithmetic changes them: regenerate with the code of this test on the
# new engine and say why in the commit.
GOLDEN = {
    "fit_map": "be8334fedd3c9b3280117bf7070530eec410467c707151392902320fc11c410d",
    "policy_map": "c9e5e8310a989339270910ee3b37f72c7b6e717f971281927923fb08a0636425",
    "fit_hv0_mle": "779526798a162b8fa72122ea0b01807b5e475f9643e71195d36a12a4079d6db8",
    "policy_hv0_mle": "8529809b331342e86745f53f29a72faa0759fcda3b2048e761582fed04a4ac4c",
    "fit_posterior": "1218d9d6dde342da17441b6206692f7378aef7cb43c6edd53e2c8f358add18bd",
    "policy_prior": "a2244f5a72b1a3c917352ffab7bbe703f2168e5a4cb3193046f27bc554bd8633",
    "policy_prior_p065": "76c4a9b4befdadff178df4dba1f7b85c99a46b7cc1d0dbf455dae8a527a3066e",
}


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the digests are of the pinned CPU arithmetic")
def test_tying_none_and_horizon_one_are_bit_identical_to_the_engine_before():
    from acslwl_jax.model import planning

    prior = ddn.paper_prior()
    mask = jnp.array([True, False, True, False])
    params = em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6))
    fit = jax.jit(em.fit_hard, static_argnames=("init", "max_iters", "hv_estimator", "track_objective", "tying"))
    policy = jax.jit(planning.policy_of, static_argnums=(1, 2))
    got = {}
    for name, kw in [("map", {}), ("hv0_mle", dict(update_hv0=True, hv_estimator="mle"))]:
        m, r = fit(jax.random.PRNGKey(0), prior, _golden_data(1), mask, mask, params, tying="none", **kw)
        got[f"fit_{name}"] = _digest((m.cpts, m.hv, r.iterations, r.hv_assign))
        got[f"policy_{name}"] = _digest(policy(m, ddn._u.PAPER_UTILITY, 1))
    d2 = _golden_data(2)
    extra = em.sufficient_counts(d2, em.transition_weights(d2.utility, d2.valid, d2.first),
                                 jnp.asarray(np.arange(300) % 3 == 0, jnp.int32))
    m, r = fit(jax.random.PRNGKey(0), prior, _golden_data(1), mask, mask, em.EMParams(jnp.asarray(2.0),
                                                                                    jnp.asarray(1e-6)), extra=extra)
    got["fit_posterior"] = _digest((m.cpts, m.hv, r.iterations, r.hv_assign))
    got["policy_prior"] = _digest(policy(prior, ddn._u.PAPER_UTILITY, 1))
    got["policy_prior_p065"] = _digest(policy(ddn.paper_prior(0.65), ddn._u.PAPER_UTILITY, 1))
    assert got == GOLDEN


def test_tying_needs_hard_em():
    with pytest.raises(ConfigError, match=r"em\.tying.*em\.method=hard") as err:
        load_config(overrides={"em.tying": "shared", "em.method": "gradient"})
    assert "\n" not in str(err.value)
    load_config(overrides={"em.tying": "hierarchical"})
    prior = ddn.paper_prior()
    x, xn, a = _hand_data(0)
    with pytest.raises(ValueError, match="em.method=hard"):
        em.fit(jax.random.PRNGKey(0), prior, _transitions(x, xn, a), BT, BT,
               em.EMParams(jnp.asarray(1.0), jnp.asarray(1e-6)), method="gradient", tying="shared")
