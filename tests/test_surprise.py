"""Tests for acslwl_jax.model.surprise (SPEC §3; paper §4.2-4.3, §5.1).

Oracles are scipy.stats and hand-written float64 NumPy formulas; statistical checks use fixed PRNG
keys and state their tolerances.
"""

import contextlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from acslwl_jax.model import surprise as S

HYP = settings(max_examples=40, deadline=None, database=None)

# Jitted once at import: hypothesis examples reuse a handful of compiled shapes.
j_entropy = jax.jit(S.entropy)
j_vi = jax.jit(S.information_dispersion)
j_kl = jax.jit(S.kl_divergence)
j_ds = jax.jit(S.surprise_divergence)


@jax.jit
def _cs_ds_s(p):
    """(C_S(i||P), D_S(e_i||P), s_i) for every outcome i of one P (k,): three (k,) arrays."""
    k = p.shape[-1]
    pb, idx = jnp.broadcast_to(p, (k, k)), jnp.arange(k)
    return (S.surprise_coefficient(pb, idx), S.surprise_divergence(jnp.eye(k, dtype=p.dtype), pb),
            S.signed_information(pb, idx))


# ------------------------------------------------------------------------------- oracles


def np_log(p, floor=1e-12):
    return np.log(np.clip(np.asarray(p, np.float64), floor, 1.0))


def np_entropy(p):
    p = np.asarray(p, np.float64)
    return -np.sum(p * np_log(p), axis=-1)


def np_vi(p):
    """Raw-moment form of eq:information dispersion, in float64."""
    p = np.asarray(p, np.float64)
    return np.sum(p * np_log(p) ** 2, axis=-1) - np_entropy(p) ** 2


def np_cross(q, p):
    return -np.sum(np.asarray(q, np.float64) * np_log(p), axis=-1)


def np_ds(q, p):
    return (np_cross(q, p) - np_entropy(p)) / np.sqrt(np.maximum(np_vi(p), 1e-12))


def np_cs(p, i):
    p = np.asarray(p, np.float64)
    return np.abs(-np_log(p)[..., i] - np_entropy(p)) / np.sqrt(np.maximum(np_vi(p), 1e-12))


def np_ip_piecewise(c):
    """eq:probability_influence_HV written literally with scipy's chi(1) CDF."""
    c = np.asarray(c, np.float64)
    f = scipy.stats.chi(df=1).cdf(np.abs(c))
    p_hv0 = np.where(c < 0, 0.5 - 0.5 * f, 0.5 + 0.5 * f)
    return 1.0 - p_hv0


@st.composite
def distributions(draw, min_k=2, max_k=8, allow_zero=True):
    """A float32 probability vector on a few fixed sizes (few compiled shapes)."""
    k = draw(st.sampled_from([s for s in (2, 3, 5, 8) if min_k <= s <= max_k]))
    lo = 0.0 if allow_zero else 1e-3
    w = np.array(draw(st.lists(st.floats(lo, 1.0), min_size=k, max_size=k)), np.float64)
    if w.sum() < 1e-3:
        w[0] = 1.0
    return (w / w.sum()).astype(np.float32)


def dirichlet(rng, shape, k, conc=1.0):
    return rng.dirichlet(np.full(k, conc), size=shape).astype(np.float32)


@contextlib.contextmanager
def debug_nans_and_infs():
    old_nans = jax.config.jax_debug_nans
    old_infs = jax.config.jax_debug_infs
    jax.config.update("jax_debug_nans", True)
    jax.config.update("jax_debug_infs", True)
    try:
        yield
    finally:
        jax.config.update("jax_debug_nans", old_nans)
        jax.config.update("jax_debug_infs", old_infs)


# ------------------------------------------------------------------ information quantities


def test_information_quantities_match_scipy_and_numpy():
    rng = np.random.default_rng(0)
    p = dirichlet(rng, (64,), 6)
    q = dirichlet(rng, (64,), 6)
    np.testing.assert_allclose(S.entropy(p), scipy.stats.entropy(p, axis=-1), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(S.information_dispersion(p), np_vi(p), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(S.cross_entropy(q, p), np_cross(q, p), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        S.kl_divergence(q, p), scipy.stats.entropy(q, p, axis=-1), rtol=1e-4, atol=1e-5
    )
    np.testing.assert_allclose(
        S.kl_divergence(q, p), S.cross_entropy(q, p) - S.entropy(q), rtol=1e-4, atol=1e-5
    )
    # V_I is the variance of the information -log p(X) under P (eq:information dispersion).
    info = -np.log(p.astype(np.float64))
    var = np.sum(p * (info - np.sum(p * info, -1, keepdims=True)) ** 2, -1)
    np.testing.assert_allclose(S.information_dispersion(p), var, rtol=1e-4, atol=1e-5)


def test_safe_log_and_zero_log_zero():
    np.testing.assert_allclose(S.safe_log(jnp.array([0.0, 1e-30, 0.5, 1.0, 2.0])),
                               [np.log(1e-12), np.log(1e-12), np.log(0.5), 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(S.safe_log(0.0, p_floor=1e-6), np.log(1e-6), rtol=1e-6)
    p = jnp.array([0.5, 0.5, 0.0])
    assert float(S.entropy(p)) == pytest.approx(np.log(2.0), rel=1e-6)
    assert float(S.information_dispersion(p)) == 0.0
    # Q puts mass where P has none: the clipped log gives -log(p_floor) per unit of mass.
    q = jnp.array([0.5, 0.0, 0.5])
    assert float(S.cross_entropy(q, p)) == pytest.approx(
        0.5 * np.log(2.0) - 0.5 * np.log(1e-12), rel=1e-5
    )
    assert float(S.entropy(jnp.array([1.0, 0.0, 0.0]))) == 0.0


# ------------------------------------------------------------------------ surprise divergence


@HYP
@given(distributions())
def test_ds_of_p_against_itself_is_zero(p):
    assert abs(float(j_ds(p, p))) < 1e-5


@HYP
@given(distributions(allow_zero=False), st.data())
def test_ds_reformulation_and_oracle(p, data):
    """eq:reformulation: D_S(Q||P) = (D_KL(Q||P) + H(Q) - H(P)) / sqrt(V_I(P))."""
    k = p.shape[-1]
    w = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=k, max_size=k)), np.float64)
    w[0] += 1e-3
    q = (w / w.sum()).astype(np.float32)
    vi = float(j_vi(p))
    if vi < 1e-3:  # near-uniform P: 1/sqrt(V_I) amplifies float32 rounding beyond the tolerance
        return
    ds = float(j_ds(q, p))
    reform = (float(j_kl(q, p)) + float(j_entropy(q)) - float(j_entropy(p))) / np.sqrt(vi)
    tol = 1e-4 * (1.0 + abs(ds)) / np.sqrt(vi)
    assert ds == pytest.approx(reform, abs=tol)
    assert ds == pytest.approx(float(np_ds(q, p)), abs=tol)


def test_ds_is_asymmetric():
    q = np.array([0.9, 0.05, 0.05], np.float32)
    p = np.array([0.4, 0.3, 0.3], np.float32)
    d_qp, d_pq = float(S.surprise_divergence(q, p)), float(S.surprise_divergence(p, q))
    assert d_qp == pytest.approx(np_ds(q, p), rel=1e-4)
    assert d_pq == pytest.approx(np_ds(p, q), rel=1e-4)
    assert abs(d_qp - d_pq) > 0.5
    # Uniform reference: V_I = 0, every Q on its support is unsurprising (exactly 0, not noise).
    assert float(S.surprise_divergence(q, jnp.full(3, 1 / 3))) == 0.0
    u220 = jnp.full(220, 1 / 220)
    assert float(S.surprise_divergence(jnp.zeros(220).at[:2].set(0.5), u220)) == 0.0


# ------------------------------------------------------------------------ surprise coefficient


@HYP
@given(distributions())
def test_cs_nonnegative_and_equals_ds_of_degenerate(p):
    cs, ds, s = (np.asarray(a) for a in _cs_ds_s(p))
    assert np.all(cs >= 0)
    np.testing.assert_allclose(cs, np.abs(ds), rtol=1e-5, atol=1e-3)
    np.testing.assert_array_equal(np.abs(s), cs)


def test_cs_matches_oracle():
    rng = np.random.default_rng(1)
    p = dirichlet(rng, (32,), 5)
    i = rng.integers(0, 5, size=32)
    expect = np.array([np_cs(p[b], i[b]) for b in range(32)])
    np.testing.assert_allclose(S.surprise_coefficient(p, i), expect, rtol=1e-4, atol=1e-4)
    # scalar index broadcast over the batch
    np.testing.assert_allclose(S.surprise_coefficient(p, 2), np_cs(p, 2), rtol=1e-4, atol=1e-4)
    # the signed version carries the sign of -log p_i - H(P)
    s = np.asarray(S.signed_information(p, i))
    sign = np.sign(-np_log(p)[np.arange(32), i] - np_entropy(p))
    np.testing.assert_array_equal(np.sign(s), sign)


def test_index_handling():
    p = jnp.array([0.7, 0.2, 0.1])
    pb = jnp.broadcast_to(p, (3, 3))
    np.testing.assert_allclose(S.surprise_coefficient(pb, jnp.array([0, 1, 2])),
                               [np_cs(p, 0), np_cs(p, 1), np_cs(p, 2)], rtol=1e-4)
    # negative indices count from the end; out-of-range indices are clipped (never NaN)
    assert float(S.surprise_coefficient(p, -1)) == float(S.surprise_coefficient(p, 2))
    assert float(S.surprise_coefficient(p, 7)) == float(S.surprise_coefficient(p, 2))
    assert float(S.surprise_coefficient(p, jnp.int32(1))) == float(S.surprise_coefficient(p, 1))


def test_utility_surprise_sign():
    p_u = jnp.array([0.7, 0.2, 0.1])
    cs = float(S.surprise_coefficient(p_u, 2))
    assert cs > 0
    assert float(S.utility_surprise(p_u, 2, u=1.0, meu=2.0)) == pytest.approx(-cs)
    assert float(S.utility_surprise(p_u, 2, u=3.0, meu=2.0)) == pytest.approx(cs)
    assert float(S.utility_surprise(p_u, 2, u=2.0, meu=2.0)) == pytest.approx(cs)  # u == MEU -> +
    # batched: per-row index, utility and MEU
    p_b = jnp.stack([p_u, p_u[::-1]])
    out = S.utility_surprise(p_b, jnp.array([2, 2]), jnp.array([0.0, 5.0]), jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(out, [-cs, float(S.surprise_coefficient(p_u[::-1], 2))], rtol=1e-6)


# --------------------------------------------------------------------- influence probability


def test_influence_probability():
    c = np.linspace(-8.0, 8.0, 401).astype(np.float32)
    ip = np.asarray(S.influence_probability(c))
    assert np.all((ip >= 0) & (ip <= 1))
    np.testing.assert_allclose(ip, np_ip_piecewise(c), atol=1e-6)
    assert np.all(np.diff(ip) <= 0)
    assert np.all(np.diff(ip[150:251]) < 0)  # strictly decreasing over |C_U| <= 2
    assert float(S.influence_probability(0.0)) == 0.5
    assert float(S.influence_probability(-1.96)) == pytest.approx(0.975, abs=1e-4)
    assert float(S.influence_probability(1.96)) == pytest.approx(0.025, abs=1e-4)
    # the detection threshold 1 - alpha/2 is crossed exactly at C_U = -z_{1-alpha/2}
    assert float(S.influence_probability(-S.z_critical(0.05))) == pytest.approx(0.975, abs=1e-6)


@HYP
@given(st.floats(allow_nan=False, allow_infinity=False, width=32))
def test_influence_probability_in_unit_interval(c):
    ip = float(S.influence_probability(np.float32(c)))
    assert 0.0 <= ip <= 1.0


# ---------------------------------------------------------------- tests, p-values, chi_1 CDF


def test_chi1_cdf_p_value_z_critical_reject():
    x = np.linspace(-3.0, 8.0, 221).astype(np.float32)
    np.testing.assert_allclose(S.chi1_cdf(x), scipy.stats.chi(df=1).cdf(x), atol=1e-6)
    c = np.linspace(0.0, 8.0, 161).astype(np.float32)
    pv = np.asarray(S.p_value(c))
    np.testing.assert_allclose(pv, 2 * scipy.stats.norm.sf(c), rtol=1e-4, atol=1e-7)
    assert np.all((pv >= 0) & (pv <= 1))
    assert float(S.p_value(0.0)) == 1.0
    assert float(S.p_value(40.0)) == 0.0  # underflows to 0, never negative
    assert float(S.z_critical(0.05)) == pytest.approx(1.959964, abs=1e-5)
    alphas = np.array([0.001, 0.01, 0.05, 0.1, 0.5], np.float32)
    np.testing.assert_allclose(
        S.z_critical(alphas), scipy.stats.norm.ppf(1 - alphas / 2), rtol=1e-5
    )
    assert np.isfinite(float(S.z_critical(0.0)))
    assert bool(S.reject(1.96, 0.05)) and not bool(S.reject(1.95, 0.05))
    np.testing.assert_array_equal(
        S.reject(jnp.array([1.0, 2.0, 3.0]), jnp.array([0.5, 0.05, 0.001])), [True, True, False]
    )
    # reject(C_S) <=> p_value(C_S) <= alpha, away from the boundary
    cs = jnp.array([0.5, 1.5, 2.5, 3.5])
    np.testing.assert_array_equal(S.reject(cs, 0.05), S.p_value(cs) <= 0.05)


# ----------------------------------------------------------------------------- edge cases


EDGE_P = {
    "degenerate": [1.0, 0.0, 0.0],
    "uniform3": [1 / 3, 1 / 3, 1 / 3],
    "uniform7": [1 / 7] * 7,
    "zero_entry": [0.5, 0.5, 0.0],
    "tiny": [1.0, 1e-30, 0.0],
    "near_degenerate": [1.0 - 1e-6, 1e-6, 0.0],
}


def _all_statistics(p):
    """Every statistic of the module for P, with every outcome observed (incl. p_i = 0)."""
    k = p.shape[-1]
    pb = jnp.broadcast_to(p, (k, k))
    idx = jnp.arange(k)
    cs = S.surprise_coefficient(pb, idx)
    cu = S.utility_surprise(pb, idx, jnp.zeros(k), jnp.ones(k))
    s = S.signed_information(pb, idx)
    return {
        "H": S.entropy(p),
        "V": S.information_dispersion(p),
        "cross": S.cross_entropy(jnp.eye(k), pb),
        "kl": S.kl_divergence(jnp.eye(k), pb),
        "kl_rev": S.kl_divergence(pb, jnp.eye(k)),
        "ds": S.surprise_divergence(jnp.eye(k), pb),
        "ds_self": S.surprise_divergence(p, p),
        "s": s,
        "cs": cs,
        "cu": cu,
        "ip": S.influence_probability(cu),
        "pv": S.p_value(cs),
        "rej": S.reject(cs, 0.05).astype(jnp.float32),
        "pooled": S.pooled_statistic(s, jnp.ones(k, bool)),
    }


j_all_statistics = jax.jit(_all_statistics)


@pytest.mark.parametrize("name", sorted(EDGE_P))
def test_edge_cases_finite_under_debug_nans(name):
    """Every statistic finite; eager under jax_debug_nans/infs checks every primitive's output."""
    p = jnp.asarray(EDGE_P[name], jnp.float32)
    with debug_nans_and_infs():
        out = _all_statistics(p)
        chex.assert_tree_all_finite(out)
        chex.assert_tree_all_finite(j_all_statistics(p))
        chex.assert_tree_all_finite(S.z_critical(jnp.array([0.0, 0.05, 1.0, 2.0])))
        chex.assert_tree_all_finite(S.pooled_statistic(jnp.ones(3), jnp.zeros(3, bool)))
    if name.startswith("uniform"):
        np.testing.assert_array_equal(out["cs"], 0.0)
        np.testing.assert_array_equal(out["ds"], 0.0)
        assert float(out["V"]) == 0.0
    if name in ("degenerate", "tiny"):
        assert float(out["cs"][0]) == 0.0  # observed at its sure outcome
        # an outcome of (numerically) zero probability is maximally surprising and rejects H0
        assert float(out["cs"][2]) > 1e6
        assert bool(out["rej"][2]) and float(out["pv"][2]) == 0.0
        assert float(out["ip"][2]) == 1.0  # negative utility surprise -> HV influence
    if name == "zero_entry":
        np.testing.assert_array_equal(out["cs"][:2], 0.0)
        assert float(out["cs"][2]) > 1e6


def test_uniform_large_support_exact_zero():
    """220 states (the predictive joint's size): naive float32 forms give O(1) spurious surprise."""
    p = jnp.full(220, 1 / 220, jnp.float32)
    assert float(S.information_dispersion(p)) == 0.0
    np.testing.assert_array_equal(S.surprise_coefficient(jnp.broadcast_to(p, (220, 220)),
                                                         jnp.arange(220)), 0.0)


def test_low_precision_dtypes_finite_and_preserved():
    for dtype in (jnp.float16, jnp.bfloat16):
        p = jnp.asarray([1.0, 0.0, 0.0], dtype)
        out = j_all_statistics(p)
        chex.assert_tree_all_finite(out)
        assert out["H"].dtype == dtype and out["cs"].dtype == dtype
        assert float(out["cs"][0]) == 0.0


def test_float64_precision_local_x64():
    if not hasattr(jax, "enable_x64"):
        pytest.skip("jax.enable_x64 context manager not available")
    rng = np.random.default_rng(2)
    p = rng.dirichlet(np.ones(5), size=16)
    q = rng.dirichlet(np.ones(5), size=16)
    with jax.enable_x64(True):
        pj, qj = jnp.asarray(p, jnp.float64), jnp.asarray(q, jnp.float64)
        h = S.entropy(pj)
        assert h.dtype == jnp.float64
        np.testing.assert_allclose(h, scipy.stats.entropy(p, axis=-1), rtol=1e-12)
        np.testing.assert_allclose(S.information_dispersion(pj), np_vi(p), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(S.surprise_divergence(qj, pj), np_ds(q, p), rtol=1e-9)
        np.testing.assert_allclose(
            S.surprise_coefficient(pj, 3), np_cs(p, 3), rtol=1e-9, atol=1e-12
        )
        assert float(S.z_critical(0.05)) == pytest.approx(scipy.stats.norm.ppf(0.975), rel=1e-12)


# -------------------------------------------------------------------- statistical checks


def test_theorem_sqrt_n_ds_is_standard_normal():
    """Theorem (§4.2, proof in the appendix): sqrt(n) D_S(P_hat||P) -> N(0, 1).

    P = [0.5, 0.3, 0.2], n = 400 draws, 4000 replications, key PRNGKey(0). Tolerances: mean
    within 0.1 of 0 (standard error 0.016), standard deviation within 0.1 of 1 (s.e. ~0.011),
    two-sided alpha = 0.05 rejection rate within [0.03, 0.07] (s.e. 0.0034).
    """
    n, reps = 400, 4000

    @jax.jit
    def simulate(key):
        p = jnp.array([0.5, 0.3, 0.2])
        x = jax.random.categorical(key, jnp.log(p), shape=(reps, n))
        p_hat = jnp.mean(jax.nn.one_hot(x, 3), axis=1)  # (reps, 3) MLE
        stat = jnp.sqrt(n) * S.surprise_divergence(p_hat, p)
        # same sample through the pooled statistic of per-draw signed information (SPEC §3)
        z = S.pooled_statistic(S.signed_information(jnp.broadcast_to(p, (reps, n, 3)), x),
                               jnp.ones((reps, n), bool))
        return stat, S.reject(jnp.abs(stat), 0.05), z

    stat, rej, z = (np.asarray(a) for a in simulate(jax.random.PRNGKey(0)))
    assert abs(stat.mean()) < 0.1
    assert abs(stat.std() - 1.0) < 0.1
    assert 0.03 <= rej.mean() <= 0.07
    np.testing.assert_allclose(z, stat, rtol=1e-4, atol=1e-4)


def test_pooled_statistic_null_distribution():
    """Pooled test under H0 with different P_t per step (Lindeberg CLT, SPEC §3 "Pooled test").

    4 fixed non-uniform P_t cycled over 120 steps, outcomes drawn from P_t, 3000 replications,
    key PRNGKey(1). All steps pooled, and a random half (independent Bernoulli mask). Tolerances:
    mean within 0.1 of 0, variance within [0.85, 1.15].
    """
    ps = jnp.array([[0.6, 0.4, 0.0, 0.0], [0.5, 0.3, 0.2, 0.0],
                    [0.1, 0.2, 0.3, 0.4], [0.05, 0.15, 0.8, 0.0]])
    steps, reps = 120, 3000

    @jax.jit
    def simulate(key):
        p_t = ps[jnp.arange(steps) % 4]  # (steps, 4)
        key_x, key_m = jax.random.split(key)
        x = jax.random.categorical(key_x, S.safe_log(p_t), shape=(reps, steps))
        s = S.signed_information(jnp.broadcast_to(p_t, (reps, steps, 4)), x)  # (reps, steps)
        mask_half = jax.random.bernoulli(key_m, 0.5, (reps, steps))
        return (S.pooled_statistic(s, jnp.ones((reps, steps), bool)),
                S.pooled_statistic(s, mask_half))

    # per-step moments under H0 are exactly mean 0, variance 1
    for p in ps:
        si = np.asarray(S.signed_information(jnp.broadcast_to(p, (4, 4)), jnp.arange(4)))
        assert float(np.sum(p * si)) == pytest.approx(0.0, abs=1e-5)
        assert float(np.sum(p * si**2)) == pytest.approx(1.0, abs=1e-4)
    for z in simulate(jax.random.PRNGKey(1)):
        z = np.asarray(z)
        assert abs(z.mean()) < 0.1
        assert 0.85 <= z.var() <= 1.15


def test_pooled_statistic_mask_handling():
    s = jnp.array([1.0, 2.0, 3.0, 100.0])
    m = jnp.array([True, True, True, False])
    assert float(S.pooled_statistic(s, m)) == pytest.approx(6 / np.sqrt(3))
    assert float(S.pooled_statistic(s, m.astype(jnp.float32))) == pytest.approx(6 / np.sqrt(3))
    assert float(S.pooled_statistic(s, jnp.zeros(4, bool))) == 0.0
    assert float(S.pooled_statistic(jnp.zeros(0), jnp.zeros(0, bool))) == 0.0
    sb = jnp.stack([s, -s])
    mb = jnp.array([[True, False, False, False], [False, False, False, False]])
    np.testing.assert_allclose(S.pooled_statistic(sb, mb), [1.0, 0.0])
    np.testing.assert_allclose(S.pooled_statistic(sb, m), [6 / np.sqrt(3), -6 / np.sqrt(3)],
                               rtol=1e-6)


# ----------------------------------------------------------------------- vmap, jit, params


def _every_function(p, q, i, u, meu):
    """All per-distribution / elementwise functions, as one pytree (one compile per mode)."""
    return {
        "entropy": S.entropy(p),
        "vi": S.information_dispersion(p),
        "cross": S.cross_entropy(q, p),
        "kl": S.kl_divergence(q, p),
        "ds": S.surprise_divergence(q, p),
        "s": S.signed_information(p, i),
        "cs": S.surprise_coefficient(p, i),
        "cu": S.utility_surprise(p, i, u, meu),
        "chi1": S.chi1_cdf(u),
        "ip": S.influence_probability(u),
        "pv": S.p_value(u),
        "rej": S.reject(jnp.abs(u), 0.05),
    }


def test_vmap_jit_and_batch_dims_agree():
    rng = np.random.default_rng(3)
    p = jnp.asarray(dirichlet(rng, (2, 4), 5))
    q = jnp.asarray(dirichlet(rng, (2, 4), 5))
    i = jnp.asarray(rng.integers(0, 5, size=(2, 4)))
    u = jnp.asarray(rng.normal(size=(2, 4)), jnp.float32)
    args = (p, q, i, u, jnp.zeros((2, 4)))
    batched = _every_function(*args)  # leading batch dims, no jit
    jitted = jax.jit(_every_function)(*args)
    vmapped = jax.jit(jax.vmap(jax.vmap(_every_function)))(*args)  # one distribution at a time
    for name in batched:
        assert batched[name].shape == (2, 4), name
        np.testing.assert_allclose(jitted[name], batched[name], rtol=1e-6, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(vmapped[name], batched[name], rtol=1e-6, atol=1e-6,
                                   err_msg=name)
    # the pooled statistic reduces the step axis: vmap over the leading (seed) axis only
    np.testing.assert_allclose(jax.vmap(S.pooled_statistic)(u, u > 0),
                               S.pooled_statistic(u, u > 0), rtol=1e-6)
    np.testing.assert_allclose(jax.jit(S.pooled_statistic)(u, u > 0),
                               S.pooled_statistic(u, u > 0), rtol=1e-6)
    # single 1-D distribution == row of the batch
    np.testing.assert_allclose(S.surprise_coefficient(p[1, 2], i[1, 2]),
                               batched["cs"][1, 2], rtol=1e-6)


def test_compiles_once():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(p, i, prm):
        cs = S.surprise_coefficient(p, i, prm.p_floor, prm.v_floor)
        return cs, S.reject(cs, prm.alpha)

    prm = S.SurpriseParams()
    prm = S.SurpriseParams(*(jnp.float32(v) for v in prm))
    p = jnp.array([0.5, 0.3, 0.2])
    for j in range(3):
        step(p, j, prm)
    step(p, 1, prm._replace(alpha=jnp.float32(0.01)))  # new alpha value, same trace


def test_surprise_params_pytree_and_vmap_over_alpha():
    prm = S.SurpriseParams()
    assert prm == (1e-12, 1e-12, 0.05)
    assert len(jax.tree.leaves(prm)) == 3
    with pytest.raises(AttributeError):
        prm.alpha = 0.1  # frozen
    grid = S.SurpriseParams(p_floor=1e-12, v_floor=1e-12, alpha=jnp.array([0.5, 0.05, 0.001]))
    out = jax.vmap(lambda g: S.reject(2.0, g.alpha), in_axes=(S.SurpriseParams(None, None, 0),))(
        grid
    )
    np.testing.assert_array_equal(out, [True, True, False])
    # a larger p_floor caps the surprise of an impossible outcome
    p = jnp.array([1.0, 0.0])
    assert float(S.signed_information(p, 1, p_floor=1e-3)) < float(S.signed_information(p, 1))
