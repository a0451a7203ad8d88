"""Tests of phase 1, causal discovery (model/discovery, engine/phase1, output/phase1; SPEC §6.1, paper §4.1)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from acslwl_jax import api
from acslwl_jax import params as P
from acslwl_jax.config import load_config
from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model import discovery as disc
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import spaces

# --------------------------------------------------------------------------------------------
# NumPy references


def np_entropy(*cols, weights=None):
    """Plug-in joint entropy of integer columns (np.unique over rows)."""
    rows = np.stack(cols, axis=1)
    w = np.ones(len(rows)) if weights is None else np.asarray(weights, float)
    _, inv = np.unique(rows, axis=0, return_inverse=True)
    counts = np.bincount(inv.ravel(), weights=w)
    return scipy.stats.entropy(counts[counts > 0])


def np_cond_entropy(y, *xs, weights=None):
    if not xs:
        return np_entropy(y, weights=weights)
    return np_entropy(y, *xs, weights=weights) - np_entropy(*xs, weights=weights)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    n = 3000
    a = rng.integers(0, 5, n)
    b = rng.integers(0, 11, n)
    c = (a + rng.integers(0, 2, n)) % 3  # depends on a
    d = rng.integers(0, 2, n)
    w = rng.random(n) < 0.9
    return a, b, c, d, w


# --------------------------------------------------------------------------------------------
# Estimators


def test_estimators_agree_with_numpy(data):
    a, b, c, d, w = data
    ja, jb, jc, jd = (jnp.asarray(v) for v in (a, b, c, d))
    tol = dict(rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(disc.entropy_of(ja, 5), np_entropy(a), **tol)
    np.testing.assert_allclose(disc.entropy_of(jb, 11, w), np_entropy(b, weights=w), **tol)
    np.testing.assert_allclose(disc.conditional_entropy(jc, 3, [(ja, 5), (jb, 11)]),
                               np_cond_entropy(c, a, b), **tol)
    np.testing.assert_allclose(disc.conditional_entropy(jc, 3, [(ja, 5)], w),
                               np_cond_entropy(c, a, weights=w), **tol)
    np.testing.assert_allclose(disc.conditional_entropy(jc, 3, []), np_entropy(c), **tol)
    mi_ref = np_entropy(a) + np_entropy(c) - np_entropy(a, c)
    np.testing.assert_allclose(disc.mutual_information(ja, 5, jc, 3), mi_ref, **tol)
    assert mi_ref > 0.1  # c depends on a
    # transfer entropy T_{(A, D) -> C} given past B, and its normalisation NormT
    te_ref = np_cond_entropy(c, b) - np_cond_entropy(c, b, a, d)
    te = disc.transfer_entropy(jc, 3, [(jb, 11)], [(ja, 5), (jd, 2)])
    np.testing.assert_allclose(te, te_ref, **tol)
    nt = disc.norm_transfer_entropy(jc, 3, [(jb, 11)], [(ja, 5), (jd, 2)])
    np.testing.assert_allclose(nt, te_ref / np_cond_entropy(c, b), rtol=1e-4, atol=2e-5)
    # a constant target: NormT is defined as 0, never NaN
    zero = jnp.zeros_like(ja)
    assert float(disc.norm_transfer_entropy(zero, 3, [(jb, 11)], [(ja, 5)])) == 0.0


def test_g_test_agrees_with_scipy(data):
    a, b, c, _, _ = data
    for x, cx, y, cy in ((a, 5, c, 3), (a, 5, b, 11)):
        counts = disc.joint_counts([(jnp.asarray(x), cx), (jnp.asarray(y), cy)])
        mi, g, dof, p = disc.g_test(counts)
        g_ref, p_ref, dof_ref, _ = scipy.stats.chi2_contingency(
            np.asarray(counts), correction=False, lambda_="log-likelihood")
        np.testing.assert_allclose(g, g_ref, rtol=1e-4, atol=1e-3)
        assert float(dof) == dof_ref == (cx - 1) * (cy - 1)
        np.testing.assert_allclose(p, p_ref, rtol=1e-3, atol=1e-6)
        np.testing.assert_allclose(g, 2 * len(x) * mi, rtol=1e-6)


def test_subset_conditional_entropies_match_direct(data):
    """Every H(T | base, S) of the extended-table method equals the direct estimate."""
    a, b, c, d, w = data
    cols = [(c, 3), (a, 5), (b, 11), (d, 2)]
    counts = disc.joint_counts([(jnp.asarray(v), k) for v, k in cols], w)
    hc = np.asarray(disc.subset_conditional_entropies(counts, 0, (1,), (2, 3)))
    cand = [b, d]
    for s in range(4):
        chosen = [cand[k] for k in range(2) if (s >> k) & 1]
        np.testing.assert_allclose(hc[s], np_cond_entropy(c, a, *chosen, weights=w),
                                   rtol=1e-5, atol=2e-5)


# --------------------------------------------------------------------------------------------
# G-test level and the causal coefficient


def test_g_test_keeps_its_level_on_independent_data():
    """400 replications of independent X (5) and Y (4), N = 1000: rejection rate near alpha.

    Under H0 the number of rejections is Binomial(400, 0.05) (sd 0.011); the tolerance 0.035
    is about 3 sd (the chi-square approximation error at ~50 expected counts per cell is small).
    """
    reps, n, alpha = 400, 1000, 0.05
    keys = jax.random.split(jax.random.PRNGKey(7), reps)

    def one(k):
        kx, ky = jax.random.split(k)
        x = jax.random.randint(kx, (n,), 0, 5)
        y = jax.random.randint(ky, (n,), 0, 4)
        return disc.g_test(disc.joint_counts([(x, 5), (y, 4)]))[3]

    p = np.asarray(jax.jit(jax.vmap(one))(keys))
    rate = float(np.mean(p < alpha))
    assert abs(rate - alpha) < 0.035, rate
    # p-values are roughly uniform under H0
    assert scipy.stats.kstest(p, "uniform").pvalue > 1e-3


def test_intratemporal_orientation_by_causal_coefficient():
    """C(X, Y) = H(X)/log|X| - H(Y)/log|Y| > alpha_c orients X -> Y (paper Definition 1)."""
    rng = np.random.default_rng(3)
    n = 5000
    d = rng.integers(0, 5, n)  # normalised entropy ~1
    ha = d + 3  # a function of D with H/log 11 = log 5 / log 11 ~ 0.67
    bt = rng.integers(0, 2, n)  # independent of D
    tvf = (d == 0).astype(int)  # H/log 2 ~ 0.72
    x = jnp.asarray(np.stack([d, ha, bt, tvf], axis=1), jnp.int32)
    g0 = disc.intratemporal_graph(x, jnp.ones(n, bool), 0.01, 0.05)
    pair = {p: k for k, p in enumerate(disc.PAIRS)}
    assert bool(g0.dependent[pair[(0, 1)]]) and int(g0.direction[pair[(0, 1)]]) == 1  # D -> HA
    assert bool(g0.dependent[pair[(0, 3)]]) and int(g0.direction[pair[(0, 3)]]) == 1  # D -> TVF
    assert not bool(g0.dependent[pair[(0, 2)]]) and int(g0.direction[pair[(0, 2)]]) == 0
    hn = np.asarray(g0.norm_entropy)
    for k, (i, j) in enumerate(disc.PAIRS):
        np.testing.assert_allclose(g0.coef[k], hn[i] - hn[j], rtol=1e-6)
    # a huge threshold leaves every dependent pair undetermined
    g1 = disc.intratemporal_graph(x, jnp.ones(n, bool), 0.01, 0.9)
    assert not np.any(np.asarray(g1.direction))


# --------------------------------------------------------------------------------------------
# Forward selection on a synthetic 2TBN


def _synthetic_2tbn(rng, n):
    """Y' depends on Y and A; Z' depends on Z only; A, B random actions (uniform)."""
    y = rng.integers(0, 3, n)
    z = rng.integers(0, 4, n)
    a = rng.integers(0, 3, n)
    b = rng.integers(0, 2, n)
    noise = rng.random(n)
    y_next = np.where(noise < 0.8, (y + a) % 3, rng.integers(0, 3, n))
    z_next = np.where(rng.random(n) < 0.7, z, rng.integers(0, 4, n))
    return y, z, a, b, y_next, z_next


def test_forward_selection_recovers_synthetic_2tbn():
    rng = np.random.default_rng(11)
    y, z, a, b, y_next, z_next = (jnp.asarray(v) for v in _synthetic_2tbn(rng, 20000))
    # Y': axes 0 = Y', 1 = Y (base), candidates 2 = A, 3 = B, 4 = Z.
    counts = disc.joint_counts([(y_next, 3), (y, 3), (a, 3), (b, 2), (z, 4)])
    sel = disc.forward_select(disc.subset_conditional_entropies(counts, 0, (1,), (2, 3, 4)), 0.02)
    assert np.asarray(sel.mask).tolist() == [True, False, False]
    assert int(sel.rank[0]) == 1 and float(sel.gain[0]) > 0.2
    np.testing.assert_allclose(sel.norm_t, np.asarray(sel.gain).sum(), rtol=1e-5)
    np.testing.assert_allclose(
        sel.norm_t, disc.norm_transfer_entropy(y_next, 3, [(y, 3)], [(a, 3)]), rtol=1e-4)
    # Z': axes 0 = Z', 1 = Z (base), candidates 2 = A, 3 = B, 4 = Y.
    counts = disc.joint_counts([(z_next, 4), (z, 4), (a, 3), (b, 2), (y, 3)])
    sel = disc.forward_select(disc.subset_conditional_entropies(counts, 0, (1,), (2, 3, 4)), 0.02)
    assert not np.any(np.asarray(sel.mask))
    assert float(sel.norm_t) == 0.0
    # the irrelevant candidates' plug-in gains are small but positive (estimator bias)
    hc = np.asarray(disc.subset_conditional_entropies(counts, 0, (1,), (2, 3, 4)))
    gains = (hc[0] - hc[[1, 2, 4]]) / hc[0]
    assert np.all(gains >= 0) and np.all(gains < 0.02)


def test_forward_selection_is_greedy_and_vmappable():
    """Hand-made entropy table: picks the largest gain first, stops below min_gain."""
    # 3 candidates, hc[s] = H(T | base, s); gains relative to hc[0] = 1.
    hc = np.ones(8)
    hc[0b001], hc[0b010], hc[0b100] = 0.9, 0.5, 0.99  # c1 best alone
    hc[0b011], hc[0b110], hc[0b101] = 0.45, 0.3, 0.89  # then c2 (0.2) beats c0 (0.05)
    hc[0b111] = 0.29  # then c0 adds 0.01 < min_gain
    sel = disc.forward_select(jnp.asarray(hc), 0.02)
    assert np.asarray(sel.mask).tolist() == [False, True, True]
    assert np.asarray(sel.rank).tolist() == [0, 1, 2]
    np.testing.assert_allclose(sel.gain, [0.0, 0.5, 0.2], atol=1e-6)
    np.testing.assert_allclose(sel.norm_t, 0.7, atol=1e-6)
    batch = jnp.stack([jnp.asarray(hc), jnp.zeros(8)])  # second: H_0 = 0, nothing selected
    out = jax.jit(jax.vmap(disc.forward_select, in_axes=(0, None)))(batch, 0.02)
    assert np.asarray(out.mask).tolist() == [[False, True, True], [False, False, False]]


# --------------------------------------------------------------------------------------------
# CPTs


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    use_sf=st.booleans(),
    use_sa=st.booleans(),
    estimator=st.sampled_from(["mle", "map"]),
    prior=st.floats(0.1, 10.0),
)
def test_estimate_cpt_properties(seed, use_sf, use_sa, estimator, prior):
    rng = np.random.default_rng(seed)
    counts = rng.poisson(0.3, size=(3, 3, 5, 11)).astype(np.float32)
    cpt = np.asarray(disc.estimate_cpt(jnp.asarray(counts), use_sf, use_sa, estimator, prior))
    np.testing.assert_allclose(cpt.sum(axis=0), 1.0, atol=1e-5)
    assert np.all(cpt >= 0) and np.all(cpt <= 1)
    pooled = counts
    if not use_sf:
        pooled = np.broadcast_to(pooled.sum(axis=2, keepdims=True), counts.shape)
        assert np.allclose(cpt, cpt[:, :, :1, :])  # constant along SF
    if not use_sa:
        pooled = np.broadcast_to(pooled.sum(axis=3, keepdims=True), counts.shape)
        assert np.allclose(cpt, cpt[:, :, :, :1])
    col = pooled.sum(axis=0, keepdims=True)
    if estimator == "mle":
        ref = np.where(col > 0, pooled / np.where(col > 0, col, 1), 1 / 3)
    else:
        ref = (pooled + prior / 3) / (col + prior)
    np.testing.assert_allclose(cpt, ref, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Random interaction in the detour world


def test_collect_restarts_and_draws_uniform_actions():
    cfg = load_config(overrides={"env.barrier": True})  # phase 1 must force it off
    params = P.phase1_static(cfg).env_params()
    assert float(params.barrier) == 0.0
    t_max, steps = 7, 2100
    smp = jax.jit(lambda k: disc.collect(k, params, steps, t_max))(jax.random.PRNGKey(5))
    x, xn, act = (np.asarray(v) for v in (smp.x, smp.x_next, smp.action))
    start = np.asarray(spaces.discretize_observation(
        env_lib.observe(env_lib.reset(None, params), params), params))
    assert np.all(np.asarray(smp.valid))
    assert np.all(x[:, 2] == 0) and np.all(xn[:, 2] == 0)  # no fence, no touch
    # a new episode starts at the start state at least every t_max steps
    starts = np.flatnonzero(np.all(x == start, axis=1))
    assert starts[0] == 0 and np.max(np.diff(starts)) <= t_max
    # inside an episode the next observation is the next step's observation
    cont = ~np.isin(np.arange(1, steps), starts)
    np.testing.assert_array_equal(xn[:-1][cont], x[1:][cont])
    # actions uniform over the 55 joint categories (chi-square goodness of fit)
    counts = np.bincount(act[:, 0] * 11 + act[:, 1], minlength=55)
    assert counts.min() > 0 and scipy.stats.chisquare(counts).pvalue > 1e-3


# --------------------------------------------------------------------------------------------
# run_phase1 (two compiled shapes: chunk 8 and chunk 3)


@pytest.fixture(scope="module")
def small_runs():
    base = {"experiment.n_seeds": 8, "phase1.steps": 5000, "experiment.seed": 3}
    full = api.run_phase1(load_config(overrides=base))
    chunked = api.run_phase1(load_config(overrides={**base, "experiment.chunk_size": 3}))
    return full, chunked


def test_detour_parents_include_actions_and_cpts_are_stochastic(small_runs):
    res, _ = small_runs
    par = res.raw.parents  # (8, 4, 6) over (SF, SA, D, HA, BT, TVF)
    for t in (0, 1):  # D', HA'
        assert np.all(par[:, t, 0] | par[:, t, 1]), disc.OBS_NAMES[t]
        assert np.all(par[:, t, 2 + t])  # own X_t always
    # BT is constant without the fence: nothing to select, the column BT=1 has no data
    assert not np.any(par[:, 2, [0, 1, 2, 3, 5]])
    bt = np.asarray(res.priors.cpts[2])
    np.testing.assert_allclose(bt[:, :, 1], 0.5, atol=1e-6)
    ddn_lib.check_ddn(res.priors)
    for t, shape in enumerate(ddn_lib.CPT_SHAPES):
        cpt = np.asarray(res.priors.cpts[t])
        assert cpt.shape == (8,) + shape
        np.testing.assert_allclose(cpt.sum(axis=1), 1.0, atol=1e-5)
        np.testing.assert_array_equal(cpt[..., 0], cpt[..., 1])
    assert np.asarray(res.priors.hv).shape == (8, 5, 11, 2, 2)
    assert not np.any(np.asarray(res.priors.hv))
    assert not np.any(np.asarray(res.priors.parents)) and not np.any(res.priors.children)


def test_edges_table_and_report(small_runs):
    res, _ = small_runs
    e = res.edges
    assert list(e.columns) == ["seed", "kind", "source", "target", "score", "p_value",
                               "oriented", "rank"]
    assert set(e.kind) <= {"intratemporal", "intertemporal"}
    assert set(e.seed) == set(range(8))
    inter = e[e.kind == "intertemporal"]
    assert set(inter.source) <= set(disc.CANDIDATE_NAMES)
    # the table lists exactly the selected parents
    assert len(inter) == int(res.raw.parents.sum())
    intra = e[e.kind == "intratemporal"]
    assert np.all(intra.p_value < 0.01)
    assert np.all(intra.score[intra.oriented] > 0.05)
    rep = res.report
    assert rep["n_seeds"] == 8 and rep["steps"] == 5000
    import json

    json.dumps(rep)  # JSON-able
    for name in disc.OBS_NAMES:
        d = rep["cpt_mean_abs_diff_vs_paper"][name]["all_columns"]
        assert 0 <= d["q05"] <= d["mean"] <= d["q95"] <= 1


def test_chunked_equals_unchunked(small_runs):
    full, chunked = small_runs
    for a, b in zip(jax.tree.leaves(full.raw), jax.tree.leaves(chunked.raw), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind in "biu":
            np.testing.assert_array_equal(a, b)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert full.edges[["seed", "kind", "source", "target"]].equals(
        chunked.edges[["seed", "kind", "source", "target"]])


def test_seed_keys_are_distinct_from_phase2_epochs():
    keys = np.asarray(disc.phase1_keys(0, 0, 4))
    root = jax.random.PRNGKey(0)
    epoch_keys = {tuple(np.asarray(jax.random.fold_in(jax.random.fold_in(root, i), e)))
                  for i, e in itertools.product(range(4), range(10))}
    assert len({tuple(k) for k in keys}) == 4
    assert not ({tuple(k) for k in keys} & epoch_keys)
