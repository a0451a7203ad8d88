"""Tests of the hard weighted EM (SPEC §5, paper §5.2 Algorithm 1) and its gradient counterpart."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acslwl_jax.model import ddn, em
from acslwl_jax.reference import numpy_reference as ref

CARDS = (5, 11, 2, 2)
BT_D = np.array([True, False, True, False])  # the paper's related set {D, BT}
BT_ONLY = np.array([False, False, True, False])
# Scripted latent: P(L = 1 | BT_t = b, D_t = d) = Q[b, d] (D_t in 0..3 only; D_t = 4 never seen).
Q = np.array([[0.10, 0.20, 0.30, 0.15, 0.10], [0.50, 0.90, 0.80, 0.70, 0.60]])
P_BT1_L = 0.97  # P(BT' = 1 | L = 1), any BT_t, any action
P_UP_L = 0.97  # P(D' = D + 1 | L = 1), else D' = D
SFS, SAS = (2, 4), (5, 8)  # the only actions in the scripted data

FIT_HARD = jax.jit(em.fit_hard, static_argnames=("init", "max_iters"))
FIT_GRAD = jax.jit(em.fit_gradient, static_argnames=("init", "steps"))
M_STEP = jax.jit(em.m_step)
E_STEP = jax.jit(em.e_step)
WEIGHTS = jax.jit(em.transition_weights)
MARGINAL = jax.jit(em.marginal_loglik)


def _prior_np():
    return [np.asarray(t[..., 0], np.float64) for t in ddn.paper_prior().cpts]


PRIOR0 = _prior_np()


def make_scripted(seed, n=2000, ep=50, noise=0.25, random_actions=False):
    """Synthetic data with a known binary latent L; HA, TVF (and L = 0 rows) from the paper prior.

    Returns a dict of NumPy arrays (float64) and the latent L.
    """
    r = np.random.default_rng(seed)
    x = np.stack([r.integers(0, 4, n), r.integers(0, 11, n), r.random(n) < 0.4,
                  r.random(n) < 0.3], axis=1).astype(np.int32)
    if random_actions:
        a = np.stack([r.integers(0, 5, n), r.integers(0, 11, n)], axis=1).astype(np.int32)
    else:
        a = np.stack([r.choice(SFS, n), r.choice(SAS, n)], axis=1).astype(np.int32)
    lat = (r.random(n) < Q[x[:, 2], x[:, 0]]).astype(np.int32)
    xn = np.zeros_like(x)
    for c in range(4):
        cols = PRIOR0[c][:, x[:, c], a[:, 0], a[:, 1]].T.copy()  # (n, K)
        if c == 2:
            cols[lat == 1] = [1 - P_BT1_L, P_BT1_L]
        if c == 0:
            up = np.zeros((n, 5))
            up[np.arange(n), x[:, 0] + 1] = P_UP_L
            up[np.arange(n), x[:, 0]] += 1 - P_UP_L
            cols[lat == 1] = up[lat == 1]
        cdf = np.cumsum(cols / cols.sum(1, keepdims=True), axis=1)
        xn[:, c] = np.minimum((r.random((n, 1)) > cdf).sum(1), cols.shape[1] - 1)
    ip = np.clip(np.where(lat == 1, 0.9, 0.1) + r.normal(0, noise, n), 0, 1)
    u = np.round(r.uniform(-5, 5, n), 2)
    pos = np.arange(n) % ep
    length = r.integers(35, ep + 1, -(-n // ep)).repeat(ep)[:n]
    d = dict(x=x, x_next=xn, action=a, ip_hv=ip, utility=u, valid=pos < length, first=pos == 0)
    return d, lat


def to_transitions(d, dtype=jnp.float32):
    return em.Transitions(
        x=jnp.asarray(d["x"], jnp.int32), x_next=jnp.asarray(d["x_next"], jnp.int32),
        action=jnp.asarray(d["action"], jnp.int32), ip_hv=jnp.asarray(d["ip_hv"], dtype),
        utility=jnp.asarray(d["utility"], dtype), valid=jnp.asarray(d["valid"]),
        first=jnp.asarray(d["first"]))


def params(kappa, tol=1e-6, dtype=jnp.float32):
    return em.EMParams(kappa=jnp.asarray(kappa, dtype), tol=jnp.asarray(tol, dtype))


@pytest.fixture(scope="module")
def scripted():
    d, lat = make_scripted(0)
    return d, lat, to_transitions(d)


@pytest.fixture(scope="module")
def prior():
    return ddn.paper_prior()


@pytest.fixture(scope="module")
def hard_fit(scripted, prior):
    _, _, data = scripted
    return FIT_HARD(jax.random.key(0), prior, data, BT_D, BT_D, params(0.01))


def assert_non_decreasing(values, rtol=1e-4):
    v = np.asarray(values, np.float64)
    drops = v[:-1] - v[1:]
    assert np.all(drops <= rtol * np.abs(v[:-1])), (v, drops.max())


def assert_column_stochastic(model, atol=1e-5):
    for t in model.cpts:
        np.testing.assert_allclose(np.asarray(t).sum(axis=0), 1.0, atol=atol)
        assert np.all(np.asarray(t) >= 0)
    hv = np.asarray(model.hv)
    assert np.all((hv >= 0) & (hv <= 1))


def unvisited_columns(d, c):
    """bool[K, 5, 11]: child-c columns (x_c, sf, sa) with no valid transition."""
    seen = np.zeros(CARDS[c:c + 1] + (5, 11), bool)
    v = d["valid"]
    seen[d["x"][v, c], d["action"][v, 0], d["action"][v, 1]] = True
    return ~seen


# --------------------------------------------------------------------------------------------
# Weights and E-step 0
# --------------------------------------------------------------------------------------------


def test_weights_hand_trace():
    u = jnp.array([1.0, 3.0, 2.5, 2.0, 5.0, 0.0, 4.0, -1.0])
    first = jnp.array([False, False, False, True, False, False, True, False])
    valid = jnp.array([True, True, True, True, True, False, True, True])
    w = np.asarray(WEIGHTS(u, valid, first))
    # i=0: 1; |1-3|+1; |3-2.5|+1; first -> 1; |2-5|+1; invalid -> 0; first -> 1; |4-(-1)|+1.
    np.testing.assert_allclose(w, [1.0, 3.0, 1.5, 1.0, 4.0, 0.0, 1.0, 6.0])
    np.testing.assert_allclose(w, ref.weights(np.asarray(u), np.asarray(valid), np.asarray(first)))
    # Without any first flag the first entry is still 1 (w_0 = 1).
    w2 = np.asarray(WEIGHTS(u[:3], jnp.ones(3, bool), jnp.zeros(3, bool)))
    np.testing.assert_allclose(w2, [1.0, 3.0, 1.5])


def test_initial_assignment():
    ip = jnp.array([0.0, 0.5, 0.5001, 0.9, 1.0, 0.95])
    valid = jnp.array([True, True, True, True, True, False])
    z = em.initial_assignment(jax.random.key(0), ip, valid, "threshold")
    assert z.dtype == jnp.int32
    np.testing.assert_array_equal(z, [0, 0, 1, 1, 1, 0])
    big = jnp.full((20000,), 0.3).at[:10].set(0.0).at[10:20].set(1.0)
    zs = em.initial_assignment(jax.random.key(1), big, jnp.ones(20000, bool), "sample")
    assert np.all(np.asarray(zs[:10]) == 0) and np.all(np.asarray(zs[10:20]) == 1)
    assert abs(float(zs[20:].mean()) - 0.3) < 0.02
    zs2 = em.initial_assignment(jax.random.key(1), big, jnp.ones(20000, bool), "sample")
    np.testing.assert_array_equal(zs, zs2)
    with pytest.raises(ValueError):
        em.initial_assignment(jax.random.key(0), ip, valid, "nope")


def test_e_step_and_likelihoods_by_hand(prior):
    """Three transitions, child BT only, P(HV=1 | .) = 0.3, P(BT'=1 | h=1) = 0.9 everywhere."""
    bt = np.asarray(prior.cpts[2]).copy()
    bt[0, ..., 1], bt[1, ..., 1] = 0.1, 0.9
    children = BT_ONLY
    model = prior._replace(cpts=prior.cpts[:2] + (jnp.asarray(bt),) + prior.cpts[3:],
                           hv=jnp.full(CARDS, 0.3), parents=BT_ONLY, children=children)
    x = jnp.array([[1, 5, 0, 0], [1, 5, 0, 0], [2, 3, 1, 1]], jnp.int32)
    xn = jnp.array([[1, 5, 1, 0], [0, 5, 0, 0], [2, 3, 1, 1]], jnp.int32)
    a = jnp.array([[4, 5], [4, 5], [0, 2]], jnp.int32)
    data = em.Transitions(x, xn, a, jnp.zeros(3), jnp.zeros(3), jnp.ones(3, bool),
                          jnp.ones(3, bool))
    # P(BT' | BT, sa) under h = 0 (prior): 0 -> 1 at sa = 5: 0.01; 0 -> 0: 0.99;
    # 1 -> 1 at sa < 5: 0.5.
    s = np.log([[0.7 * 0.01, 0.3 * 0.9], [0.7 * 0.99, 0.3 * 0.1], [0.7 * 0.5, 0.3 * 0.9]])
    np.testing.assert_array_equal(em.e_step(model, data), [1, 0, 0])
    w = jnp.array([1.0, 2.0, 0.5])
    z = jnp.array([1, 1, 0])
    np.testing.assert_allclose(em.complete_loglik(model, data, w, z),
                               1.0 * s[0, 1] + 2.0 * s[1, 1] + 0.5 * s[2, 0], rtol=1e-6)
    marg = np.log(np.exp(s).sum(1))
    np.testing.assert_allclose(em.marginal_loglik(model, data, w),
                               (np.array([1, 2, 0.5]) * marg).sum(), rtol=1e-6)
    # Ties go to 0: equal slices and P(HV=1) = 0.5.
    tie = model._replace(cpts=prior.cpts, hv=jnp.full(CARDS, 0.5))
    np.testing.assert_array_equal(em.e_step(tie, data), [0, 0, 0])
    # Non-children do not enter the E-step: making D a (non-child) HV-dependent CPT changes nothing.
    d = np.asarray(prior.cpts[0]).copy()
    d[..., 1] = np.roll(d[..., 0], 1, axis=0)
    other = model._replace(cpts=(jnp.asarray(d),) + model.cpts[1:])
    np.testing.assert_array_equal(em.e_step(other, data), [1, 0, 0])
    # ... but as a child it does (h = 1 column rolled: T[x', x, 1] = T[x' - 1, x, 0]):
    # D 1 -> 1 (sf=4): 1/3 vs 2/3; 1 -> 0: 2/3 vs 0; 2 -> 2 (sf=0): 1 vs 0.
    d_h = np.array([[1 / 3, 2 / 3], [2 / 3, 0.0], [1.0, 0.0]])
    s_d = s + np.log(np.maximum(d_h, 1e-12))
    both = other._replace(children=BT_D)
    np.testing.assert_array_equal(em.e_step(both, data), np.argmax(s_d, 1))
    np.testing.assert_allclose(em.marginal_loglik(both, data, w),
                               (np.array([1, 2, 0.5]) * np.log(np.exp(s_d).sum(1))).sum(),
                               rtol=1e-5)
    # max_parameter_change: the largest absolute difference anywhere.
    assert float(em.max_parameter_change(model, other)) == pytest.approx(np.abs(d - np.asarray(
        prior.cpts[0])).max())
    assert float(em.max_parameter_change(model, model._replace(hv=model.hv.at[0, 0, 0, 0].set(
        0.9)))) == pytest.approx(0.6)


# --------------------------------------------------------------------------------------------
# Recovery of a scripted latent
# --------------------------------------------------------------------------------------------


def test_scripted_latent_recovery(scripted, prior, hard_fit):
    d, lat, data = scripted
    model, res = hard_fit
    assert bool(res.converged) and 1 <= int(res.iterations) < 100
    # P(HV = 1 | BT, D) within 0.1 of the truth on every visited cell (D in 0..3).
    hv = np.asarray(model.hv)
    for b in range(2):
        for dd in range(4):
            assert abs(hv[dd, 0, b, 0] - Q[b, dd]) < 0.1, (b, dd, hv[dd, 0, b, 0])
    # ... and within 0.06 of the oracle (the M-step with the true L), i.e. EM error only.
    w = WEIGHTS(data.utility, data.valid, data.first)
    oracle = M_STEP(prior, data, w, jnp.asarray(lat), BT_D, BT_D, 0.01)
    np.testing.assert_allclose(hv[:4], np.asarray(oracle.hv)[:4], atol=0.06)
    # The children's h = 1 columns that have data (>= 20 weight of L = 1 transitions).
    for c, row_of in ((2, lambda x: 1), (0, lambda x: x + 1)):
        t = np.asarray(model.cpts[c])[..., 1]
        n = np.zeros(t.shape[1:])
        v = d["valid"] & (lat == 1)
        np.add.at(n, (d["x"][v, c], d["action"][v, 0], d["action"][v, 1]), 1.0)
        checked = 0
        for xc, sf, sa in zip(*np.nonzero(n >= 20), strict=True):
            assert abs(t[row_of(xc), xc, sf, sa] - 0.97) < 0.12, (c, xc, sf, sa)
            checked += 1
        assert checked >= 8
    # The HV table depends on (D, BT) only.
    assert np.all(hv == hv[:, :1, :, :1])
    # Hard EM never decreases its objective; with kappa small the loglik follows it.
    assert_non_decreasing(res.objective)
    assert_non_decreasing(res.loglik)
    assert float(res.final_loglik) == float(res.loglik[-1])
    it = int(res.iterations)
    assert np.all(np.asarray(res.loglik)[it:] == np.asarray(res.loglik)[it])
    # The learned model explains the data better than the prior with the HV switched off.
    assert float(res.marginal_loglik) > float(MARGINAL(prior._replace(children=BT_D), data, w))


def test_loglik_non_decreasing_mle(scripted, prior):
    _, _, data = scripted
    _, res = FIT_HARD(jax.random.key(0), prior, data, BT_D, BT_D, params(0.0))
    assert int(res.iterations) >= 2
    assert_non_decreasing(res.loglik)
    np.testing.assert_array_equal(res.loglik, res.objective)  # kappa = 0: objective = loglik


@settings(max_examples=12, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1),
       mask=st.sampled_from([BT_D, BT_ONLY, np.array([True, True, True, True]),
                             np.array([False, True, False, True])]),
       kappa=st.sampled_from([0.0, 0.3, 2.0]), update_hv0=st.booleans(),
       noise=st.sampled_from([0.1, 0.4]))
def test_objective_non_decreasing_property(prior, seed, mask, kappa, update_hv0, noise):
    """On noisy data with every action and any mask, the MAP objective never decreases."""
    d, _ = make_scripted(seed, noise=noise, random_actions=True)
    data = to_transitions(d)
    model, res = FIT_HARD(jax.random.key(seed), prior, data, mask, mask, params(kappa),
                          update_hv0=update_hv0)
    assert_non_decreasing(res.objective)
    assert_column_stochastic(model)
    ddn.check_ddn(model)


# --------------------------------------------------------------------------------------------
# Agreement with the plain NumPy reference (Algorithm 1 as written in SPEC §5)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kappa,update_hv0,parents,children",
    [(0.01, False, BT_D, BT_D), (1.0, True, BT_D, BT_D), (0.0, False, BT_ONLY, BT_D)],
)
def test_matches_reference_float64(kappa, update_hv0, parents, children):
    d, _ = make_scripted(7, noise=0.35)
    with jax.enable_x64(True):
        prior64 = [np.asarray(t[..., 0]) for t in ddn.paper_prior(dtype=jnp.float64).cpts]
    assert prior64[0].dtype == np.float64
    out = ref.fit_hard(prior64, d["x"], d["x_next"], d["action"], d["ip_hv"], d["utility"],
                       d["valid"], d["first"], parents, children, kappa, 1e-9, max_iters=100,
                       update_hv0=update_hv0)
    assert out["iterations"] >= 2
    with jax.enable_x64(True):
        prior = ddn.paper_prior(dtype=jnp.float64)
        data = to_transitions(d, jnp.float64)
        p = params(kappa, 1e-9, jnp.float64)
        w = WEIGHTS(data.utility, data.valid, data.first)
        np.testing.assert_allclose(w, out["weights"], rtol=1e-12)
        # Step by step: the same assignments and CPTs at every iteration.
        model = None
        for t in range(out["iterations"] + 1):
            if t == 0:
                z = em.initial_assignment(None, data.ip_hv, data.valid)
            else:
                z = E_STEP(model, data)  # under the previous parameters
            np.testing.assert_array_equal(z, out["assignments"][t])
            model = M_STEP(prior, data, w, z, parents, children, p.kappa, update_hv0)
            np.testing.assert_allclose(model.hv, out["hv"][t], rtol=0, atol=1e-12)
            for a, b in zip(model.cpts, out["cpts"][t], strict=True):
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        # The while_loop: same iteration count, final CPTs, logliks.
        fitted, res = FIT_HARD(jax.random.key(0), prior, data, parents, children, p,
                               update_hv0=update_hv0)
        assert int(res.iterations) == out["iterations"]
        np.testing.assert_allclose(fitted.hv, out["hv"][-1], atol=1e-12)
        for a, b in zip(fitted.cpts, out["cpts"][-1], strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)
        ll = np.asarray(res.loglik)
        np.testing.assert_allclose(ll[: out["iterations"] + 1], out["loglik"], rtol=1e-10)
        np.testing.assert_allclose(res.marginal_loglik, out["marginal_loglik"], rtol=1e-10)
        np.testing.assert_allclose(res.max_change, out["max_change"], atol=1e-12)
        assert bool(res.converged) == (out["max_change"] <= 1e-9)
    # float32 (the default): the same fit up to float32 rounding.
    fitted32, res32 = FIT_HARD(jax.random.key(0), ddn.paper_prior(), to_transitions(d),
                               parents, children, params(kappa, 1e-6), update_hv0=update_hv0)
    assert fitted32.hv.dtype == jnp.float32
    assert int(res32.iterations) == out["iterations"]
    np.testing.assert_allclose(fitted32.hv, out["hv"][-1], atol=1e-5)
    for a, b in zip(fitted32.cpts, out["cpts"][-1], strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


# --------------------------------------------------------------------------------------------
# Fallbacks and masks
# --------------------------------------------------------------------------------------------


def test_fallbacks(scripted, prior, hard_fit):
    d, _, data = scripted
    model, _ = hard_fit
    hv = np.asarray(model.hv)
    assert np.all(hv[4] == 0.5)  # D_t = 4 never visited: exactly uniform
    assert np.all(hv[:4] != 0.5)
    for c in range(4):
        t, p0 = np.asarray(model.cpts[c]), np.asarray(prior.cpts[c][..., 0])
        np.testing.assert_array_equal(t[..., 0], p0)  # update_hv0 = False: h = 0 slice is prior
        un = unvisited_columns(d, c)
        assert un.any() and (~un).any()
        np.testing.assert_array_equal(t[..., 1][:, un], p0[:, un])  # no data: the prior exactly
    # With update_hv0 the h = 0 slice of a child is learned where it has data, prior elsewhere.
    m1, _ = FIT_HARD(jax.random.key(0), prior, data, BT_D, BT_D, params(0.01), update_hv0=True)
    for c in (0, 2):
        t, p0 = np.asarray(m1.cpts[c]), np.asarray(prior.cpts[c][..., 0])
        un = unvisited_columns(d, c)
        np.testing.assert_array_equal(t[..., 0][:, un], p0[:, un])
        np.testing.assert_array_equal(t[..., 1][:, un], p0[:, un])
        assert np.abs(t[..., 0] - p0).max() > 1e-3
    # No valid data at all: everything falls back, for any kappa (also 0).
    empty = data._replace(valid=jnp.zeros_like(data.valid))
    w0 = WEIGHTS(empty.utility, empty.valid, empty.first)
    for kappa in (0.0, 1.0):
        m = M_STEP(prior, empty, w0, jnp.ones_like(empty.valid, jnp.int32), BT_D, BT_D, kappa,
                   True)
        assert np.all(np.asarray(m.hv) == 0.5)
        for t, tp in zip(m.cpts, prior.cpts, strict=True):
            np.testing.assert_array_equal(t, tp)


def test_masks_bt_only(scripted, prior):
    d, _, data = scripted
    model, res = FIT_HARD(jax.random.key(0), prior, data, BT_ONLY, BT_ONLY, params(0.01))
    np.testing.assert_array_equal(model.parents, BT_ONLY)
    np.testing.assert_array_equal(model.children, BT_ONLY)
    for c in (0, 1, 3):  # D, HA, TVF independent of HV, both slices equal to the prior
        t = np.asarray(model.cpts[c])
        np.testing.assert_array_equal(t[..., 1], t[..., 0])
        np.testing.assert_array_equal(t[..., 0], np.asarray(prior.cpts[c][..., 0]))
    bt = np.asarray(model.cpts[2])
    assert np.abs(bt[..., 1] - bt[..., 0]).max() > 0.1
    hv = np.asarray(model.hv)
    assert np.all(hv == hv[:1, :1, :, :1])  # depends on BT only
    assert hv[0, 0, 1, 0] > hv[0, 0, 0, 0]
    assert_column_stochastic(model)
    ddn.check_ddn(model)
    # The {D, BT} fit too.
    assert_column_stochastic(FIT_HARD(jax.random.key(0), prior, data, BT_D, BT_D,
                                      params(0.01))[0])
    # No parents at all: P(HV = 1) is one number, the weighted share of HV = 1.
    none = np.zeros(4, bool)
    m0, _ = FIT_HARD(jax.random.key(0), prior, data, none, BT_ONLY, params(0.0))
    assert np.all(np.asarray(m0.hv) == np.asarray(m0.hv).flat[0])


# --------------------------------------------------------------------------------------------
# vmap over seeds
# --------------------------------------------------------------------------------------------


def test_vmap_equals_per_seed(prior):
    n_seeds = 16
    ds = [make_scripted(100 + s, noise=0.05 + 0.03 * s,
                        random_actions=bool(s % 2))[0] for s in range(n_seeds)]
    datas = [to_transitions(d) for d in ds]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *datas)
    masks = np.stack([BT_D if s % 3 else BT_ONLY for s in range(n_seeds)])
    kappa = jnp.asarray([0.0, 0.01, 1.0, 0.1] * 4, jnp.float32)
    tol = jnp.full((n_seeds,), 1e-6, jnp.float32).at[0].set(1e9).at[5].set(1e9)
    ps = em.EMParams(kappa=kappa, tol=tol)
    keys = jax.random.split(jax.random.key(3), n_seeds)
    vfit = jax.jit(jax.vmap(em.fit_hard, in_axes=(0, None, 0, 0, 0, 0)))
    vm, vr = vfit(keys, prior, batch, masks, masks, ps)
    iters = np.asarray(vr.iterations)
    assert iters[0] == 1 and iters[5] == 1  # stopped after one iteration (huge tol)
    assert iters.max() >= 3 and len(set(iters.tolist())) >= 3, iters
    for s in range(n_seeds):
        m, r = FIT_HARD(keys[s], prior, datas[s], masks[s], masks[s],
                        em.EMParams(kappa[s], tol[s]))
        assert int(r.iterations) == iters[s]
        np.testing.assert_allclose(vm.hv[s], m.hv, atol=1e-6)
        for a, b in zip(vm.cpts, m.cpts, strict=True):
            np.testing.assert_allclose(a[s], b, atol=1e-6)
        for f in ("loglik", "objective", "marginal_loglik", "max_change"):
            np.testing.assert_allclose(getattr(vr, f)[s], getattr(r, f), rtol=1e-6)
        assert bool(vr.converged[s]) == bool(r.converged)
    # The early seed is untouched by the later iterations of the others: it is exactly
    # M-step(E-step(M-step 0)).
    d0 = datas[0]
    w = WEIGHTS(d0.utility, d0.valid, d0.first)
    z0 = em.initial_assignment(None, d0.ip_hv, d0.valid)
    m0 = M_STEP(prior, d0, w, z0, masks[0], masks[0], kappa[0])
    m1 = M_STEP(prior, d0, w, E_STEP(m0, d0), masks[0], masks[0], kappa[0])
    np.testing.assert_allclose(vm.hv[0], m1.hv, atol=1e-6)
    for a, b in zip(vm.cpts, m1.cpts, strict=True):
        np.testing.assert_allclose(a[0], b, atol=1e-6)
    assert np.all(np.asarray(vr.loglik[0])[1:] == np.asarray(vr.loglik[0])[1])


def test_where_any_is_the_plain_where_under_vmap_for_every_mix_of_lanes():
    # where_any skips fn under vmap when no lane has pred; every lane must still get the plain where.
    x = jnp.arange(24, dtype=jnp.float32).reshape(4, 6) / 7.0
    other = -jnp.ones((4, 6), jnp.float32)
    for pred in ([False] * 4, [True] * 4, [False, True, False, False]):
        pred = jnp.asarray(pred)
        got = jax.jit(jax.vmap(lambda p, a, o: em.where_any(p, jnp.sqrt, o, a)))(pred, x, other)
        np.testing.assert_array_equal(got, jnp.where(pred[:, None], jnp.sqrt(x), other))
    # An unbatched pred with batched arguments, and no vmap at all.
    got = jax.vmap(lambda a: em.where_any(jnp.asarray(True), jnp.sqrt, other[0], a))(x)
    np.testing.assert_array_equal(got, jnp.sqrt(x))
    np.testing.assert_array_equal(em.where_any(jnp.asarray(False), jnp.sqrt, other[0], x[0]), other[0])


def test_fits_are_the_same_bits_whether_or_not_a_lane_makes_ha_a_child(prior):
    # In a batch where no seed has HA (or TVF) as a child, EM skips their blend and their change
    # (em.where_any); a batch with one more seed whose children include HA and TVF computes them
    # for every lane. The other seeds' fits must be bit for bit the same either way.
    n = 8
    datas = [to_transitions(make_scripted(200 + s, noise=0.05 + 0.02 * s)[0]) for s in range(n)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *datas)
    keys = jax.random.split(jax.random.key(5), n)
    vfit = jax.jit(jax.vmap(lambda k, d, m: em.fit_hard(k, prior, d, m, m, params(0.1), track_objective=False)))
    skipped = np.stack([BT_D if s % 2 else BT_ONLY for s in range(n)])
    computed = skipped.copy()
    computed[-1] = True  # the last seed makes every table a child table of the batch
    a, ra = vfit(keys, batch, skipped)
    b, rb = vfit(keys, batch, computed)
    assert int(np.asarray(rb.iterations)[-1]) >= 1
    for s in range(n - 1):
        np.testing.assert_array_equal(a.hv[s], b.hv[s])
        for ta, tb in zip(a.cpts, b.cpts, strict=True):
            np.testing.assert_array_equal(ta[s], tb[s])
        for f in ("iterations", "final_loglik", "marginal_loglik", "max_change"):
            np.testing.assert_array_equal(getattr(ra, f)[s], getattr(rb, f)[s])


# --------------------------------------------------------------------------------------------
# Gradient counterpart
# --------------------------------------------------------------------------------------------


def test_gradient_improves_marginal(scripted, prior):
    d, _, data = scripted
    p = params(0.01)
    w = WEIGHTS(data.utility, data.valid, data.first)
    z0 = em.initial_assignment(None, data.ip_hv, data.valid)
    m0 = M_STEP(prior, data, w, z0, BT_D, BT_D, p.kappa)
    start = float(MARGINAL(m0, data, w))
    model, res = FIT_GRAD(jax.random.key(0), prior, data, BT_D, BT_D, p)
    assert int(res.iterations) == 200 and res.loglik.shape == (201,)
    assert float(res.marginal_loglik) >= start
    assert float(res.marginal_loglik) > start + 1.0  # a real improvement, not rounding
    np.testing.assert_allclose(res.marginal_loglik, MARGINAL(model, data, w), rtol=1e-6)
    np.testing.assert_allclose(res.objective[0], start + float(em.log_prior(m0, prior, p.kappa)),
                               rtol=1e-4)
    assert float(res.objective[-1]) > float(res.objective[0])
    np.testing.assert_allclose(
        res.final_loglik, em.complete_loglik(model, data, w, E_STEP(model, data)), rtol=1e-6)
    # Fallbacks kept exactly; h = 0 slices stay the prior; masks respected.
    hv = np.asarray(model.hv)
    assert np.all(hv[4] == 0.5) and np.all(hv == hv[:, :1, :, :1])
    for c in range(4):
        t, p0 = np.asarray(model.cpts[c]), np.asarray(prior.cpts[c][..., 0])
        np.testing.assert_array_equal(t[..., 0], p0)
        if c in (1, 3):
            np.testing.assert_array_equal(t[..., 1], p0)
        un = unvisited_columns(d, c)
        np.testing.assert_array_equal(t[..., 1][:, un], p0[:, un])
    assert_column_stochastic(model)
    # vmappable: 3 seeds at once equal the per-seed runs.
    ds = [to_transitions(make_scripted(s, n=2000)[0]) for s in (1, 2, 3)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ds)
    vfit = jax.jit(jax.vmap(lambda dd: em.fit_gradient(jax.random.key(0), prior, dd, BT_D, BT_D,
                                                       p, update_hv0=True)))
    vm, vr = vfit(batch)
    for s, dd in enumerate(ds):
        m, r = FIT_GRAD(jax.random.key(0), prior, dd, BT_D, BT_D, p, update_hv0=True)
        np.testing.assert_allclose(vm.hv[s], m.hv, atol=1e-5)
        for a, b in zip(vm.cpts, m.cpts, strict=True):
            np.testing.assert_allclose(a[s], b, atol=1e-5)
        np.testing.assert_allclose(vr.marginal_loglik[s], r.marginal_loglik, rtol=1e-5)


# --------------------------------------------------------------------------------------------
# jit == no jit; dispatch
# --------------------------------------------------------------------------------------------


def test_jit_equals_nojit(prior):
    """fit_hard (and so weights, E-step 0, E- and M-steps, likelihoods) with jit disabled."""
    d, _ = make_scripted(11, n=300, noise=0.3)
    data = to_transitions(d)
    p = params(0.1)
    key = jax.random.key(5)
    jm, jr = FIT_HARD(key, prior, data, BT_D, BT_D, p, init="sample", max_iters=20)
    with jax.disable_jit():
        m, r = em.fit_hard(key, prior, data, BT_D, BT_D, p, init="sample", max_iters=20)
    assert int(r.iterations) == int(jr.iterations) >= 2
    np.testing.assert_allclose(m.hv, jm.hv, atol=1e-6)
    for ta, tb in zip(m.cpts, jm.cpts, strict=True):
        np.testing.assert_allclose(ta, tb, atol=1e-6)
    for f in ("loglik", "objective", "marginal_loglik"):
        np.testing.assert_allclose(getattr(r, f), getattr(jr, f), rtol=1e-5)
    assert bool(r.converged) == bool(jr.converged)
    # max_iters bounds the loop: with a tolerance never met it runs exactly max_iters iterations.
    _, capped = FIT_HARD(key, prior, data, BT_D, BT_D, params(0.1, -1.0), init="sample",
                         max_iters=20)
    assert int(capped.iterations) == 20 and not bool(capped.converged)


def test_fit_dispatch(prior):
    d, _ = make_scripted(12, n=300)
    data = to_transitions(d)
    p = params(0.1)
    key = jax.random.key(0)
    args = (key, prior, data, BT_D, BT_D, p)

    def jaxpr(f, **kw):
        return str(jax.make_jaxpr(lambda *a: f(*a, **kw))(*args))

    assert jaxpr(em.fit, method="hard", max_iters=7) == jaxpr(em.fit_hard, max_iters=7)
    assert jaxpr(em.fit, method="gradient", steps=3, learning_rate=0.1) == jaxpr(
        em.fit_gradient, steps=3, learning_rate=0.1)
    assert jaxpr(em.fit, method="hard") != jaxpr(em.fit, method="gradient")
    with pytest.raises(ValueError):
        em.fit(*args, method="soft")


def test_untracked_objective_gives_the_same_fit(scripted, prior, hard_fit):
    """track_objective=False (the engine's setting) gives the same fit (to float rounding: the two
    programs are compiled differently) and the same iteration count."""
    _, _, data = scripted
    fit = jax.jit(lambda d: em.fit_hard(jax.random.key(0), prior, d, BT_D, BT_D, params(0.01),
                                        track_objective=False))
    model, result = fit(data)
    ref_model, ref_result = hard_fit
    for a, b in zip(jax.tree.leaves(model), jax.tree.leaves(ref_model), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(result.loglik), np.asarray(ref_result.loglik), rtol=1e-5)
    assert int(result.iterations) == int(ref_result.iterations)


def _steps_reference(key, prior, data, mask, p, max_iters=100):
    """fit_hard(track_objective=False) written out from the public steps, as it was computed before the
    scores were carried: every E-step and log-likelihood from the model's own scores."""
    kappa, tol = p.kappa, p.tol
    w = em.transition_weights(data.utility, data.valid, data.first)
    z = em.initial_assignment(key, data.ip_hv, data.valid)
    model = em.m_step(prior, data, w, z, mask, mask, kappa)
    ll = em.complete_loglik(model, data, w, z)

    def body(c):
        model, z, it, change, ll, running = c
        z_new = em.e_step(model, data)
        new = em.m_step(prior, data, w, z_new, mask, mask, kappa)
        ch = em.max_parameter_change(new, model)
        out = (new, z_new, it + 1, ch, em.complete_loglik(new, data, w, z_new), (ch > tol) & (it + 1 < max_iters))
        return jax.tree.map(lambda a, b: jnp.where(running, a, b), out, c)

    c = (model, z, jnp.int32(0), jnp.float32(jnp.inf), ll, jnp.asarray(True))
    model, z, it, change, ll, _ = jax.lax.while_loop(lambda c: c[-1], body, c)
    return model, it, ll, em.marginal_loglik(model, data, w)


def _prefix_sets(constant_utility=False):
    """8 data sets of 600 rows with five epochs of 50 played (the rest of the buffer empty)."""
    sets = []
    for seed in range(8):
        d, _ = make_scripted(seed, n=600, ep=50)
        valid = d["valid"].copy()
        valid[250:] = False  # five chunks of 50 played, the rest of the buffer empty
        d = {**d, "valid": valid}
        for k in ("x", "x_next", "action"):
            d[k][250:] = 0
        if constant_utility:  # every weight 1 (em.transition_weights): every count an exact integer
            d["utility"] = np.zeros_like(d["utility"])
        sets.append(to_transitions(d))
    return jax.tree.map(lambda *a: jnp.stack(a), *sets)


def test_fit_reads_only_the_written_prefix_and_reuses_each_models_scores(prior):
    """em.Prefix (em.data=cumulative: the epochs played so far) gives the fit of the whole buffer bit for
    bit, and the loop written out from the public row-by-row steps (e_step, m_step, complete_loglik)
    gives the same fit up to the order of the additions: the same iterations, the models and
    log-likelihoods within float32 round-off. Vmapped over 8 data sets, as the engine fits its seeds
    (unbatched, XLA may compile the whole-buffer scatters differently)."""
    data = _prefix_sets()
    mask = jnp.asarray([True, False, True, False])
    p = params(1.0)
    key = jax.random.key(3)

    def fit(d, prefix):
        return em.fit_hard(key, prior, d, mask, mask, p, track_objective=False, prefix=prefix)

    whole = jax.jit(jax.vmap(lambda d: fit(d, None)))(data)
    part = jax.jit(jax.vmap(lambda d, n: fit(d, em.Prefix(n, 50)), in_axes=(0, None)))(data, jnp.int32(5))
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(part), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    model, it, ll, marginal = jax.jit(jax.vmap(lambda d: _steps_reference(key, prior, d, mask, p)))(data)
    for a, b in zip(jax.tree.leaves(whole[0]), jax.tree.leaves(model), strict=True):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(whole[1].iterations), np.asarray(it))
    assert np.asarray(it).min() >= 1
    np.testing.assert_allclose(np.asarray(whole[1].final_loglik), np.asarray(ll), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(whole[1].marginal_loglik), np.asarray(marginal), rtol=1e-6)
    visits = jax.jit(jax.vmap(lambda d, n: em.visit_counts(d, jnp.float32, em.Prefix(n, 50)).hv,
                              in_axes=(0, None)))(data, jnp.int32(5))
    np.testing.assert_array_equal(np.asarray(visits), np.asarray(jax.vmap(lambda d: em.visit_counts(d).hv)(data)))


def test_summed_weights_give_the_row_by_row_m_steps_when_every_sum_is_exact(prior):
    """The M-steps after the first add each distinct transition once with its rows' summed weight
    (em.distinct_weights): with every weight 1 each count is an exact integer whatever the order, so
    the fit equals the row-by-row loop bit for bit (any error in which rows a distinct transition
    stands for, or in the imputation it carries, would move a count by a whole weight)."""
    data = _prefix_sets(constant_utility=True)
    w = np.asarray(jax.vmap(em.transition_weights)(data.utility, data.valid, data.first))
    assert np.all(w[np.asarray(data.valid)] == 1.0)
    mask = jnp.asarray([True, True, True, True])
    p = params(0.3)
    key = jax.random.key(5)
    fitted, res = jax.jit(jax.vmap(lambda d: em.fit_hard(key, prior, d, mask, mask, p, track_objective=False,
                                                         prefix=em.Prefix(jnp.int32(5), 50))))(data)
    model, it, _, _ = jax.jit(jax.vmap(lambda d: _steps_reference(key, prior, d, mask, p)))(data)
    assert np.asarray(it).min() >= 2
    np.testing.assert_array_equal(np.asarray(res.iterations), np.asarray(it))
    for a, b in zip(jax.tree.leaves(fitted), jax.tree.leaves(model), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert res.hv_assign.shape == data.valid.shape  # the last imputation comes back row by row
    assert not np.any(np.asarray(res.hv_assign)[~np.asarray(data.valid)])


def test_distinct_transitions_give_the_scores_bit_for_bit(prior):
    """em.distinct (issue 21): each transition maps to its distinct (x, a, x'), the loop scores
    ceil(n distinct / DISTINCT_CHUNK) chunks, and the scores gathered back equal em._scores bit for
    bit, with and without a prefix. Data with repeated rows (as the agent's), vmapped over 4 sets
    whose distinct counts span one to several chunks."""
    sets = []
    for seed, base in enumerate((20, 70, 150, 300)):
        d, _ = make_scripted(seed, n=base, ep=50, random_actions=True)
        pick = np.random.default_rng(seed).integers(0, base, 600)
        sets.append({k: v[pick] for k, v in d.items()})
    data = jax.tree.map(lambda *a: jnp.stack(a), *[to_transitions(d) for d in sets])
    mask = jnp.asarray([True, True, True, False])
    model, _ = jax.vmap(lambda d: em.fit_hard(jax.random.key(0), prior, d, mask, mask, params(1.0)))(data)
    assert float(jnp.min(jnp.abs(model.hv - 0.5))) < 0.5  # an active HV (not all 0 or 1)
    for prefix in (None, em.Prefix(jnp.int32(8), 50)):
        dist = jax.jit(jax.vmap(lambda d, p=prefix: em.distinct(d, p)))(data)
        inside = np.arange(600) < (600 if prefix is None else 400)
        np.testing.assert_array_equal(np.asarray(dist.inside), np.broadcast_to(inside, (4, 600)))
        for i, d in enumerate(sets):
            key = np.asarray(em._transition_key(to_transitions(d)))[inside]
            n_distinct = len(np.unique(key))
            assert int(dist.chunks[i]) == -(-n_distinct // em.DISTINCT_CHUNK)
            inv = np.asarray(dist.inverse[i])[inside]
            assert inv.max() == n_distinct - 1
            for k in ("x", "x_next", "action"):
                np.testing.assert_array_equal(np.asarray(getattr(dist.rows, k)[i])[inv], d[k][inside])
        assert int(dist.chunks.max()) > 1 and int(dist.chunks.min()) == 1
        got = jax.jit(jax.vmap(em._distinct_scores))(model, dist)
        want = jax.jit(jax.vmap(lambda m, d, p=prefix: em._scores(m, d, p)))(model, data)
        np.testing.assert_array_equal(np.asarray(got).view(np.uint32), np.asarray(want).view(np.uint32))


def test_flat_counts_equal_the_scatter_counts_bit_for_bit():
    """The flat-table counts of hard EM's loop (issue 21: one scatter, indices built once per fit, a 1-D
    scatter per chunk under vmap) equal _hv_raw_counts and _child_counts bit for bit: unbatched, vmapped
    with a shared prefix and with one prefix per data set (the rows past each are dropped)."""
    sets = [to_transitions(make_scripted(seed, n=400, ep=50, random_actions=True)[0]) for seed in range(3)]
    data = jax.tree.map(lambda *a: jnp.stack(a), *sets)
    w = jax.vmap(lambda d: em.transition_weights(d.utility, d.valid, d.first))(data)
    z = jax.vmap(lambda d: em.initial_assignment(jax.random.key(1), d.ip_hv, d.valid, "sample"))(data)

    def both(d, w, z, prefix):
        index = em.flat_index(d, prefix)
        ones, counts = em._flat_counts(index, w, z, jnp.float32, prefix)
        total = em._flat_total(index, w, jnp.float32, prefix)
        want_total, want_ones = em._hv_raw_counts(d, w, z, jnp.float32, prefix)
        want = [em._child_counts(d, w, z, c, jnp.float32, prefix) for c in range(4)]
        return (total, ones, counts), (want_total, want_ones, want)

    def check(got, want):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a).view(np.uint32), np.asarray(b).view(np.uint32))

    check(*jax.jit(lambda d, w, z: both(d, w, z, None))(sets[0], w[0], z[0]))
    check(*jax.jit(jax.vmap(lambda d, w, z: both(d, w, z, em.Prefix(jnp.int32(5), 50))))(data, w, z))
    chunks = jnp.asarray([2, 8, 5], jnp.int32)
    got, want = jax.jit(jax.vmap(lambda d, w, z, n: both(d, w, z, em.Prefix(n, 50))))(data, w, z, chunks)
    check(got, want)
    assert float(jnp.sum(got[0][0])) < float(jnp.sum(got[0][1]))  # the prefixes cut different rows


def test_flat_m_step_with_previous_counts_is_the_m_step_bit_for_bit(prior):
    """em.data=posterior (no prefix): m_step adds the previous fits' counts to fresh scatters, which XLA
    turns into scatters that start from them; the flat path starts from them explicitly and gives the
    same model bit for bit, unbatched and vmapped (a different order of the additions moves floats by
    ulps). A prefix comes with em.data=cumulative only, whose previous counts are zero."""
    sets = [to_transitions(make_scripted(seed, n=300, ep=50)[0]) for seed in range(3)]
    old = [to_transitions(make_scripted(seed + 10, n=300, ep=50)[0]) for seed in range(3)]
    mask = jnp.asarray([True, False, True, False])

    def both(d, dold, prefix):
        w = em.transition_weights(d.utility, d.valid, d.first)
        z = em.initial_assignment(None, d.ip_hv, d.valid)
        wold = em.transition_weights(dold.utility, dold.valid, dold.first)
        extra = em.sufficient_counts(dold, wold, em.initial_assignment(None, dold.ip_hv, dold.valid))
        index = em.flat_index(d, prefix)
        ones, counts = em._flat_counts(index, w, z, jnp.float32, prefix, extra)
        flat = em._blend(prior, em._flat_total(index, w, jnp.float32, prefix, extra), ones, counts, mask, mask,
                         jnp.float32(2.0), False, None, "map", "none", 1.0, 1.0, 30)
        return flat, em.m_step(prior, d, w, z, mask, mask, 2.0, extra=extra, prefix=prefix)

    def check(got, want):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a).view(np.uint8), np.asarray(b).view(np.uint8))

    check(*jax.jit(lambda d, o: both(d, o, None))(sets[0], old[0]))
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    check(*jax.jit(jax.vmap(lambda d, o: both(d, o, None)))(stack(sets), stack(old)))
