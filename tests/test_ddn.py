"""Tests of acslwl_jax.model.ddn: paper prior, validation, predictive distributions, exact MEU."""

import itertools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acslwl_jax.model import ddn
from acslwl_jax.model.ddn import DDN

CARDS = (5, 11, 2, 2)
STATES = np.array(list(itertools.product(*(range(n) for n in CARDS))), np.int32)  # (220, 4)
ACTIONS = np.array(list(itertools.product(range(5), range(11))), np.int32)  # (55, 2)
SF = np.arange(5)[:, None]
SA = np.arange(11)[None, :]

# One compiled version of each entry point, reused by every test.
# (model, int[n, 4]) -> float[n, 5, 11]
eu_states = jax.jit(jax.vmap(ddn.expected_utility, in_axes=(None, 0)))
select_states = jax.jit(jax.vmap(ddn.select_action, in_axes=(None, 0)))
joint_fn = jax.jit(ddn.predictive_joint)
pred_fn = jax.jit(ddn.predictive)


# ------------------------------------------------------------------------------------------
# Helpers: an independent reading of the formulas, random models, the brute-force oracle
# ------------------------------------------------------------------------------------------


def _ha_reference(p):
    """HA CPT [11, 11, 5, 11] from a band description of the printed matrix.

    Column j has F1 on the diagonal, F_k^- in row j-1 and F_k^+ in row j+1 (mod 11), with
    k = 1 (j <= 2), 2 (3..5), 3 (6, 7), 4 (8..10).
    """
    s = (SA - 5) / 5
    q = SF / 6
    pos, neg = np.maximum(0, s) + 0 * q, np.maximum(0, -s) + 0 * q
    f1 = p * (1 - abs(s)) + (1 - p) * (1 - q)
    minus = {1: p * pos + (1 - p) * q, 2: p * neg + (1 - p) * q, 3: p * neg, 4: p * pos}
    plus = {1: p * neg, 2: p * pos, 3: p * pos + (1 - p) * q, 4: p * neg + (1 - p) * q}
    t = np.zeros((11, 11, 5, 11))
    for j in range(11):
        k = 1 if j <= 2 else 2 if j <= 5 else 3 if j <= 7 else 4
        t[j, j] = f1
        t[(j - 1) % 11, j] = minus[k]
        t[(j + 1) % 11, j] = plus[k]
    return t


def _random_model(seed, hv_active=True):
    """Random column-stochastic CPTs with different h slices, a random full-joint HV table."""
    rng = np.random.default_rng(seed)
    cpts = []
    for n in CARDS:
        cols = rng.gamma(0.5, size=(n, 5, 11, 2, n)) + 1e-3
        cpts.append(np.moveaxis(cols / cols.sum(-1, keepdims=True), -1, 0))
    hv = rng.uniform(size=CARDS) if hv_active else np.zeros(CARDS)
    return DDN(
        cpts=tuple(jnp.asarray(c, jnp.float32) for c in cpts),
        hv=jnp.asarray(hv, jnp.float32),
        parents=jnp.ones(4, bool),
        children=jnp.ones(4, bool),
    )


def _u_ref(xn):
    """Base utility of an outcome, from SPEC §2."""
    d, ha, bt, tvf = xn
    return -10.0 if bt == 1 else -2.0 * d - abs(ha - 5) + 10.0 * tvf


ENERGY_REF = np.array([[2 + 0.1 * math.sqrt(sf) + 0.1 * math.sqrt(abs(sa - 5)) for sa in range(11)]
                       for sf in range(5)])  # (5, 11)


def _oracle_joint(tables, hv, x):
    """P(x' | x, a) for all x' and all 55 actions, enumerated state by state: [5,11,2,2,5,11]."""
    w = (1 - hv[tuple(x)], hv[tuple(x)])
    cols = [t[:, x[i]] for i, t in enumerate(tables)]  # (n, 5, 11, 2)
    out = np.zeros(CARDS + (5, 11))
    for xn in itertools.product(*(range(n) for n in CARDS)):
        for h in range(2):
            prod = np.ones((5, 11))
            for i in range(4):
                prod = prod * cols[i][xn[i], :, :, h]
            out[xn] += w[h] * prod
    return out


def _oracle_eu(model):
    """EU[x, sf, sa] = sum_x' P(x' | x, a) U(x', a), explicit over the 220 x 220 x 55 grid."""
    tables = [np.asarray(t, np.float64) for t in model.cpts]
    hv = np.asarray(model.hv, np.float64)
    u_next = {xn: _u_ref(xn) - ENERGY_REF for xn in itertools.product(*(range(n) for n in CARDS))}
    eu = np.zeros((len(STATES), 5, 11))
    for k, x in enumerate(STATES):
        joint = _oracle_joint(tables, hv, x)
        for xn, util in u_next.items():
            eu[k] += joint[xn] * util
    return eu


@pytest.fixture(scope="module")
def prior():
    return ddn.paper_prior()


@pytest.fixture(scope="module")
def rand_model():
    return _random_model(1)


# ------------------------------------------------------------------------------------------
# Paper prior
# ------------------------------------------------------------------------------------------


def test_paper_prior_structure(prior):
    assert [t.shape for t in prior.cpts] == [(5, 5, 5, 11, 2), (11, 11, 5, 11, 2),
                                             (2, 2, 5, 11, 2), (2, 2, 5, 11, 2)]
    assert all(t.dtype == jnp.float32 for t in prior.cpts)
    assert prior.hv.shape == (5, 11, 2, 2) and not np.any(np.asarray(prior.hv))
    assert prior.parents.dtype == jnp.bool_ and not np.any(np.asarray(prior.parents))
    assert prior.children.dtype == jnp.bool_ and not np.any(np.asarray(prior.children))
    for t in prior.cpts:
        t = np.asarray(t)
        np.testing.assert_array_equal(t[..., 1], t[..., 0])
    ddn.check_ddn(prior)


@pytest.mark.parametrize("p", [0.0, 0.2, 0.37, 1.0])
def test_paper_prior_columns_sum_to_one_everywhere(p):
    model = ddn.paper_prior(p)
    for t in model.cpts:
        t = np.asarray(t, np.float64)
        assert t.min() >= 0 and t.max() <= 1
        # every (x_prev, sf, sa, h): 55 actions x both h
        np.testing.assert_allclose(t.sum(axis=0), 1.0, atol=1e-6)
    for t in ddn._paper_prior_np(p):  # the float64 construction itself
        np.testing.assert_allclose(t.sum(axis=0), 1.0, atol=1e-12)


@pytest.mark.parametrize("p", [0.0, 0.2, 0.37, 1.0])
def test_paper_prior_ha_matches_band_reading(p):
    got = np.asarray(ddn.paper_prior(p).cpts[1], np.float64)[..., 0]
    np.testing.assert_allclose(got, _ha_reference(p), atol=1e-6)


def test_paper_prior_ha_hand_entries(prior):
    t = np.asarray(prior.cpts[1], np.float64)[..., 0]
    # (sf=2, sa=7), p=0.2: s = 0.4, q = 1/3.
    f1 = 0.2 * 0.6 + 0.8 * (2 / 3)
    f1m = 0.2 * 0.4 + 0.8 / 3
    f4p = 0.8 / 3  # p max(0, -s) = 0
    a = (2, 7)
    for j in range(11):
        assert t[(j, j) + a] == pytest.approx(f1, abs=1e-6)
    assert t[(10, 0) + a] == pytest.approx(f1m, abs=1e-6)  # wrap: row 10 of column 0 is F1-
    assert t[(0, 10) + a] == pytest.approx(f4p, abs=1e-6)  # wrap: row 0 of column 10 is F4+
    assert t[(1, 0) + a] == pytest.approx(0.0, abs=1e-7)  # F1+ = -p min(0, s) = 0
    assert t[(4, 3) + a] == pytest.approx(0.2 * 0.4, abs=1e-6)  # F2+
    assert t[(2, 3) + a] == pytest.approx(0.8 / 3, abs=1e-6)  # F2-
    # (sf=0, sa=2): s = -0.6, no forward drift; F1 = 0.2 * 0.4 + 0.8.
    b = (0, 2)
    assert t[(0, 0) + b] == pytest.approx(0.88, abs=1e-6)
    assert t[(1, 0) + b] == pytest.approx(0.12, abs=1e-6)  # F1+ = 0.2 * 0.6
    assert t[(0, 10) + b] == pytest.approx(0.12, abs=1e-6)  # F4+
    assert t[(10, 0) + b] == pytest.approx(0.0, abs=1e-7)  # F1- = 0
    # Only three non-zeros per column.
    assert np.all((t > 0).sum(axis=0) <= 3)


def test_paper_prior_depth(prior):
    t = np.asarray(prior.cpts[0], np.float64)[..., 0]
    np.testing.assert_allclose(t[:, 0], np.broadcast_to(np.array([0.9999, 1e-4, 0, 0, 0])[:, None,
                               None], (5, 5, 11)), atol=1e-7)
    for j in range(1, 5):
        np.testing.assert_allclose(t[j - 1, j], np.broadcast_to(SF / 6, (5, 11)), atol=1e-7)
        np.testing.assert_allclose(t[j, j], np.broadcast_to(1 - SF / 6, (5, 11)), atol=1e-7)
    assert t[2, 3, 3, 0] == pytest.approx(0.5)  # sf = 3: halfway


def test_paper_prior_tvf(prior):
    t = np.asarray(prior.cpts[3], np.float64)[..., 0]
    np.testing.assert_allclose(t[:, 0], np.broadcast_to([[[0.9]], [[0.1]]], (2, 5, 11)), atol=1e-7)
    assert t[0, 1, 3, 0] == pytest.approx(0.4, abs=1e-7)  # r = 1
    assert t[0, 1, 3, 5] == pytest.approx(0.01, abs=1e-7)  # r = 0
    assert t[0, 1, 1, 7] == pytest.approx(0.4 * 0.4 + 0.01 * 0.6, abs=1e-7)  # r = 0.4
    assert t[1, 1, 1, 7] == pytest.approx(0.6 * 0.4 + 0.99 * 0.6, abs=1e-7)


def test_paper_prior_bt_and_spec7_marginals(prior):
    t = np.asarray(prior.cpts[2], np.float64)[..., 0]
    assert t[0, 0, 2, 5] == pytest.approx(0.99) and t[1, 0, 2, 5] == pytest.approx(0.01)
    assert t[0, 0, 4, 0] == pytest.approx(0.95) and t[0, 0, 0, 10] == pytest.approx(0.95)
    assert t[0, 1, 1, 3] == pytest.approx(0.5)
    assert t[0, 1, 1, 5] == pytest.approx(0.6)
    assert t[0, 1, 1, 8] == pytest.approx(0.65) and t[1, 1, 1, 8] == pytest.approx(0.35)
    # SPEC §7: the uniform marginal over the 55 actions.
    stay = t[0, 0].mean()
    assert stay == pytest.approx((0.99 + 10 * 0.95) / 11, abs=1e-6)
    assert round(stay, 3) == 0.954
    leave = t[0, 1].mean()
    assert leave == pytest.approx((5 * 0.5 + 0.6 + 5 * 0.65) / 11, abs=1e-6)  # 0.57727...
    print(f"uniform-marginal P(BT'=0|BT=1) = {leave:.6f} (the paper prints 0.673, unreachable)")
    assert leave < 0.673 and t[0, 1].max() < 0.673


@pytest.mark.parametrize("p", [1.5, -0.1, float("nan")])
def test_paper_prior_rejects_bad_p(p):
    with pytest.raises(ValueError, match=r"agent\.p"):
        ddn.paper_prior(p)


def test_paper_prior_float64():
    with jax.enable_x64(True):
        m64 = ddn.paper_prior(dtype=jnp.float64)
        assert m64.cpts[1].dtype == jnp.float64
        ddn.check_ddn(m64, atol=1e-12)
        eu64 = ddn.expected_utility(m64, jnp.array([3, 2, 1, 0]))
        assert eu64.dtype == jnp.float64
    eu32 = ddn.expected_utility(ddn.paper_prior(), jnp.array([3, 2, 1, 0]))
    assert eu32.dtype == jnp.float32
    np.testing.assert_allclose(eu32, eu64, atol=1e-5)


# ------------------------------------------------------------------------------------------
# check_ddn
# ------------------------------------------------------------------------------------------


def _with_table(model, i, table):
    cpts = list(model.cpts)
    cpts[i] = jnp.asarray(table)
    return model._replace(cpts=tuple(cpts))


def test_check_ddn_accepts_valid(prior, rand_model):
    """Valid models (single and stacked) pass: check_ddn returns None without raising."""
    stacked = jax.tree.map(lambda *a: jnp.stack(a), prior, ddn.paper_prior(0.5))
    for model in (prior, rand_model, stacked):
        assert ddn.check_ddn(model) is None


def test_check_ddn_rejects_bad_column(prior):
    t = np.array(prior.cpts[1])
    t[3, 4, 2, 7, 0] += 0.01  # column (x_prev=4, sf=2, sa=7, h=0) sums to 1.01
    t[3, 4, 2, 7, 1] += 0.01
    with pytest.raises(ValueError, match=r"cpts\[HA\].*x_prev=4, sf=2, sa=7"):
        ddn.check_ddn(_with_table(prior, 1, t))


def test_check_ddn_rejects_out_of_range_and_nan(prior):
    t = np.array(prior.cpts[2])
    t[0, 1, 0, 0, :] = -0.5
    t[1, 1, 0, 0, :] = 1.5  # sums to 1 but out of range
    with pytest.raises(ValueError, match=r"cpts\[BT\].*\[0, 1\]"):
        ddn.check_ddn(_with_table(prior, 2, t))
    t = np.array(prior.cpts[0])
    t[0, 0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"cpts\[D\].*NaN"):
        ddn.check_ddn(_with_table(prior, 0, t))


def test_check_ddn_rejects_shapes_and_structure(prior, rand_model):
    with pytest.raises(ValueError, match=r"cpts\[TVF\].*shape"):
        ddn.check_ddn(_with_table(prior, 3, np.full((2, 2, 5, 10, 2), 0.5)))
    with pytest.raises(ValueError, match=r"hv"):
        ddn.check_ddn(prior._replace(hv=prior.hv + 2.0))
    with pytest.raises(ValueError, match=r"parents"):
        ddn.check_ddn(prior._replace(parents=jnp.zeros(3, bool)))
    # A non-child with different h slices.
    with pytest.raises(ValueError, match=r"cpts\[D\].*not an HV child"):
        ddn.check_ddn(ddn.with_hidden_variable(rand_model, [True] * 4, [False, True, True, True]))
    # An HV table varying along a non-parent.
    with pytest.raises(ValueError, match=r"hv.*not an HV parent"):
        ddn.check_ddn(ddn.with_hidden_variable(rand_model, [True, True, False, True], [True] * 4))


def test_with_hidden_variable(prior):
    fn = jax.jit(ddn.with_hidden_variable)
    m = fn(prior, jnp.array([True, False, True, False]), jnp.array([1, 0, 1, 0]))
    np.testing.assert_array_equal(m.parents, [True, False, True, False])
    np.testing.assert_array_equal(m.children, [True, False, True, False])
    assert m.children.dtype == jnp.bool_
    for a, b in zip(m.cpts, prior.cpts, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(m.hv, prior.hv)


# ------------------------------------------------------------------------------------------
# Expected utility against the brute-force oracle
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["prior", "random_hv"])
def test_expected_utility_matches_bruteforce(which, prior, rand_model):
    model = prior if which == "prior" else rand_model
    got = np.asarray(eu_states(model, STATES))  # (220, 5, 11)
    ref = _oracle_eu(model)
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=1e-5)
    # and the MEU decision agrees with the oracle wherever the oracle's best is clear
    actions, meu = select_states(model, STATES)
    flat = ref.reshape(len(STATES), 55)
    best = np.argmax(flat, axis=1)
    gap = np.sort(flat, axis=1)[:, -1] - np.sort(flat, axis=1)[:, -2]
    clear = gap > 1e-3
    np.testing.assert_array_equal((np.asarray(actions) @ [11, 1])[clear], best[clear])
    np.testing.assert_allclose(np.asarray(meu), flat.max(axis=1), atol=1e-4)


def test_hidden_variable_changes_expected_utility(rand_model):
    """The HV mixture matters: EU with hv != 0 differs from both pure-h models."""
    x = jnp.array([2, 6, 1, 0])
    eu = ddn.expected_utility(rand_model, x)
    h = float(ddn.hv_probability(rand_model, x))
    eu0 = ddn.expected_utility(rand_model._replace(hv=jnp.zeros((5, 11, 2, 2))), x)
    eu1 = ddn.expected_utility(rand_model._replace(hv=jnp.ones((5, 11, 2, 2))), x)
    np.testing.assert_allclose(eu, (1 - h) * eu0 + h * eu1, atol=1e-4)
    assert float(jnp.max(jnp.abs(eu0 - eu1))) > 0.1


# ------------------------------------------------------------------------------------------
# Predictive distributions
# ------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(s=st.integers(0, 219), a=st.integers(0, 54), seed=st.integers(0, 3))
def test_predictive_marginals_of_joint(s, a, seed):
    model = _random_model(seed)
    x, action = jnp.asarray(STATES[s]), jnp.asarray(ACTIONS[a])
    joint = np.asarray(joint_fn(model, x, action), np.float64)
    assert joint.shape == (5, 11, 2, 2) and joint.min() >= 0
    np.testing.assert_allclose(joint.sum(), 1.0, atol=1e-5)
    margs = pred_fn(model, x, action)
    for i, m in enumerate(margs):
        assert m.shape == (CARDS[i],)
        other = tuple(k for k in range(4) if k != i)
        np.testing.assert_allclose(m, joint.sum(axis=other), atol=1e-6)
        np.testing.assert_allclose(float(m.sum()), 1.0, atol=1e-5)


def test_predictive_joint_matches_oracle(rand_model):
    tables = [np.asarray(t, np.float64) for t in rand_model.cpts]
    hv = np.asarray(rand_model.hv, np.float64)
    for k in (0, 57, 131, 219):
        x = STATES[k]
        ref = _oracle_joint(tables, hv, x)  # (5, 11, 2, 2, 5, 11)
        for sf, sa in ((0, 0), (2, 7), (4, 10)):
            got = joint_fn(rand_model, jnp.asarray(x), jnp.array([sf, sa]))
            np.testing.assert_allclose(got, ref[..., sf, sa], atol=1e-6)


def test_no_hv_gives_product_of_h0_columns(rand_model):
    model = rand_model._replace(hv=jnp.zeros((5, 11, 2, 2)))  # h = 1 slices differ, unused
    x, a = jnp.array([3, 9, 1, 1]), jnp.array([1, 4])
    cols = [np.asarray(t)[:, int(x[i]), 1, 4, 0] for i, t in enumerate(model.cpts)]
    ref = np.einsum("a,b,c,d->abcd", *cols)
    np.testing.assert_allclose(joint_fn(model, x, a), ref, rtol=1e-6, atol=1e-8)
    for m, c in zip(pred_fn(model, x, a), cols, strict=True):
        np.testing.assert_array_equal(m, c)  # exact: weights are (1, 0)


def test_transition_columns_and_hv_probability(rand_model):
    x = jnp.array([4, 1, 0, 1])
    cols = jax.jit(ddn.transition_columns)(rand_model, x)
    for i, (c, t) in enumerate(zip(cols, rand_model.cpts, strict=True)):
        assert c.shape == (CARDS[i], 5, 11, 2)
        np.testing.assert_array_equal(c, np.asarray(t)[:, int(x[i])])
    assert float(ddn.hv_probability(rand_model, x)) == float(rand_model.hv[4, 1, 0, 1])


# ------------------------------------------------------------------------------------------
# MEU decision and ties
# ------------------------------------------------------------------------------------------


def test_argmax_ties_go_to_lowest_flat_index():
    eu = jnp.zeros((5, 11))
    a, m = ddn.argmax_action(eu)
    np.testing.assert_array_equal(a, [0, 0])
    assert a.dtype == jnp.int32 and float(m) == 0.0
    eu = jnp.full((5, 11), -3.0).at[3, 2].set(1.5).at[1, 6].set(1.5).at[4, 10].set(1.5)
    a, m = jax.jit(ddn.argmax_action)(eu)
    np.testing.assert_array_equal(a, [1, 6])  # flat 17 < 35 < 54
    assert float(m) == 1.5
    # batched
    a, m = ddn.argmax_action(jnp.stack([eu, jnp.zeros((5, 11))]))
    np.testing.assert_array_equal(a, [[1, 6], [0, 0]])


def test_argmax_action_equals_first_maximum_on_many_ties():
    # EU drawn from 3 values: most rows hold several maxima; the one-pass reduction must give
    # jnp.argmax's first maximum and jnp.max's value in every row, batched and under jit.
    rng = np.random.default_rng(7)
    eu = jnp.asarray(rng.integers(0, 3, size=(4, 300, 5, 11)).astype(np.float32) * 0.5 - 1.0)
    eu = eu.at[0, :, 0, 0].set(-0.0).at[0, :, 0, 1].set(0.0)  # -0 == +0: a tie, to the lower index
    eu = eu.at[1].set(-jnp.inf)  # all -inf (never in the engine): index 0, as jnp.argmax
    a, m = jax.jit(ddn.argmax_action)(eu)
    flat = eu.reshape(4, 300, 55)
    want = np.asarray(jnp.argmax(flat, axis=-1))
    np.testing.assert_array_equal(np.asarray(a[..., 0] * 11 + a[..., 1]), want)
    np.testing.assert_array_equal(np.asarray(m), np.asarray(jnp.max(flat, axis=-1)))


def test_argmax_by_action_equals_argmax_action_on_many_ties():
    # The policy table's running maximum over the action axis (first) against the one-pass
    # reduction over the last: the same first maximum, the same MEU bits (-0 vs +0 included).
    rng = np.random.default_rng(11)
    eu = jnp.asarray(rng.integers(0, 3, size=(4, 300, 5, 11)).astype(np.float32) * 0.5 - 1.0)
    eu = eu.at[0, :, 0, 0].set(-0.0).at[0, :, 0, 1].set(0.0).at[2, :, 4, 10].set(0.5)
    eu = eu.at[1].set(-jnp.inf)
    a, m = jax.jit(ddn.argmax_action)(eu)
    a2, m2 = jax.jit(ddn.argmax_by_action)(jnp.moveaxis(eu.reshape(4, 300, 55), -1, 0))
    np.testing.assert_array_equal(np.asarray(a2), np.asarray(a))
    np.testing.assert_array_equal(np.asarray(m2), np.asarray(m))
    np.testing.assert_array_equal(np.signbit(np.asarray(m2)), np.signbit(np.asarray(m)))
    assert a2.dtype == jnp.int32 and a2.shape == (4, 300, 2)


@pytest.mark.parametrize("k", [2, 3])
def test_eu_by_action_is_eu_table_bit_for_bit(rand_model, k):
    """The action-first EU table holds eu_table's entries, bit for bit, for a binary and a ternary HV,
    alone and vmapped over models; its policy is argmax_action of eu_table."""
    model = rand_model if k == 2 else ddn.with_hv_card(rand_model, k)
    if k == 3:
        hv = np.random.default_rng(3).uniform(0.0, 0.5, size=(5, 11, 2, 2, 2)).astype(np.float32)
        cpts = tuple(t.at[..., 2].set(jnp.roll(t[..., 1], 1, axis=-1)) for t in model.cpts)
        model = model._replace(hv=jnp.asarray(hv), cpts=cpts)
    batch = jax.tree.map(lambda a: jnp.stack([a, a[::-1] if a.ndim > 1 and a.dtype != jnp.bool_ else a]), model)
    for m, fn in ((model, jax.jit), (batch, lambda f: jax.jit(jax.vmap(f)))):
        by_action = fn(lambda q: ddn.eu_by_action(ddn.step_tables(q)))(m)
        last = fn(lambda q: ddn.eu_table(ddn.step_tables(q)))(m)
        want = np.moveaxis(np.asarray(last).reshape(last.shape[:-2] + (55,)), -1, -5)
        np.testing.assert_array_equal(np.asarray(by_action), want)
        policy = fn(ddn.policy_of)(m)
        a, meu = fn(lambda q: ddn.argmax_action(ddn.eu_table(ddn.step_tables(q))))(m)
        np.testing.assert_array_equal(np.asarray(policy.action), np.asarray(a))
        np.testing.assert_array_equal(np.asarray(policy.meu), np.asarray(meu))


def test_select_action_exact_tie_in_a_model():
    """Only (0,4) and (0,6) avoid the bump; they tie exactly (E_SA symmetric): lowest index wins."""
    d = np.zeros((5, 5, 5, 11, 2))
    d[0] = 1.0  # D' = 0 always
    ha = np.zeros((11, 11, 5, 11, 2))
    ha[5] = 1.0  # HA' = 5 always
    tvf = np.zeros((2, 2, 5, 11, 2))
    tvf[1] = 1.0  # TVF' = 1 always
    bt = np.zeros((2, 2, 5, 11, 2))
    bt[1] = 1.0  # bump ...
    for sa in (4, 6):  # ... except for (0, 4) and (0, 6)
        bt[0, :, 0, sa] = 1.0
        bt[1, :, 0, sa] = 0.0
    model = DDN(tuple(jnp.asarray(t, jnp.float32) for t in (d, ha, bt, tvf)),
                jnp.zeros((5, 11, 2, 2)), jnp.zeros(4, bool), jnp.zeros(4, bool))
    ddn.check_ddn(model)
    x = jnp.array([2, 3, 1, 0])
    eu = np.asarray(ddn.expected_utility(model, x))
    assert eu[0, 4] == eu[0, 6] == eu.max()
    assert eu[0, 4] == pytest.approx(10 - 2 - 0.1, abs=1e-5)
    a, meu = jax.jit(ddn.select_action)(model, x)
    np.testing.assert_array_equal(a, [0, 4])
    assert float(meu) == eu.max()


def test_select_action_meu_is_max_eu(rand_model, prior):
    for model in (prior, rand_model):
        eus = np.asarray(eu_states(model, STATES)).reshape(len(STATES), 55)
        actions, meu = select_states(model, STATES)
        actions = np.asarray(actions)
        np.testing.assert_array_equal(meu, eus.max(axis=1))
        flat = actions[:, 0] * 11 + actions[:, 1]
        np.testing.assert_array_equal(flat, np.argmax(eus, axis=1))
        np.testing.assert_array_equal(eus[np.arange(len(STATES)), flat], meu)


def test_policy_table_is_select_action_of_every_state_bit_for_bit(rand_model, prior):
    """The epoch's policy table (one broadcast over the 220 states) gives, for every x_t, the same
    action and the same MEU bits as select_action of that x_t (ties included: the tie model)."""
    d = np.zeros((5, 5, 5, 11, 2))
    d[0] = 1.0
    bt = np.zeros((2, 2, 5, 11, 2))
    bt[1] = 1.0
    for sa in (4, 6):
        bt[0, :, 0, sa], bt[1, :, 0, sa] = 1.0, 0.0
    ha, tvf = np.zeros((11, 11, 5, 11, 2)), np.zeros((2, 2, 5, 11, 2))
    ha[5], tvf[1] = 1.0, 1.0
    tie = DDN(tuple(jnp.asarray(t, jnp.float32) for t in (d, ha, bt, tvf)),
              jnp.zeros((5, 11, 2, 2)), jnp.zeros(4, bool), jnp.zeros(4, bool))
    for model in (prior, rand_model, tie):
        policy = jax.jit(ddn.policy_of)(model)
        assert policy.action.shape == (5, 11, 2, 2, 2) and policy.meu.shape == (5, 11, 2, 2)
        actions, meu = select_states(model, STATES)
        np.testing.assert_array_equal(np.asarray(policy.action).reshape(-1, 2), actions)
        np.testing.assert_array_equal(np.asarray(policy.meu).reshape(-1), meu)
        a, m = ddn.lookup(policy, jnp.asarray(STATES[7]))
        np.testing.assert_array_equal(a, actions[7])
        assert float(m) == float(meu[7])
    assert np.all(np.asarray(ddn.policy_of(tie).action)[..., 1] == 4)  # the tie goes to (0, 4)


# ------------------------------------------------------------------------------------------
# jit / vmap
# ------------------------------------------------------------------------------------------


def test_jit_equals_nojit(rand_model):
    x, a = jnp.array([1, 8, 0, 1]), jnp.array([3, 2])
    with jax.disable_jit():
        eu_n = ddn.expected_utility(rand_model, x)
        j_n = ddn.predictive_joint(rand_model, x, a)
        s_n = ddn.select_action(rand_model, x)
        p_n = ddn.predictive(rand_model, x, a)
    np.testing.assert_allclose(jax.jit(ddn.expected_utility)(rand_model, x), eu_n, rtol=1e-6,
                               atol=1e-6)
    np.testing.assert_allclose(joint_fn(rand_model, x, a), j_n, rtol=1e-6, atol=1e-9)
    s_j = jax.jit(ddn.select_action)(rand_model, x)
    np.testing.assert_array_equal(s_j[0], s_n[0])
    np.testing.assert_allclose(s_j[1], s_n[1], rtol=1e-6, atol=1e-5)
    for pj, pn in zip(pred_fn(rand_model, x, a), p_n, strict=True):
        np.testing.assert_allclose(pj, pn, rtol=1e-6, atol=1e-9)


def test_compiles_once_across_states_and_models(prior, rand_model):
    fn = jax.jit(chex.assert_max_traces(ddn.select_action, n=1))
    for model in (prior, rand_model):
        for s in (0, 100, 219):
            fn(model, jnp.asarray(STATES[s]))


def test_vmap_over_models(prior, rand_model):
    models = [prior, rand_model, ddn.paper_prior(0.5), _random_model(7)]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *models)
    assert stacked.cpts[1].shape == (4, 11, 11, 5, 11, 2)
    x = jnp.array([3, 4, 1, 0])
    eus = jax.jit(jax.vmap(ddn.expected_utility, in_axes=(0, None)))(stacked, x)
    acts, meus = jax.jit(jax.vmap(ddn.select_action, in_axes=(0, None)))(stacked, x)
    xs = jnp.asarray(STATES[[3, 50, 77, 200]])
    joints = jax.vmap(ddn.predictive_joint, in_axes=(0, 0, None))(stacked, xs, jnp.array([2, 9]))
    for k, m in enumerate(models):
        np.testing.assert_allclose(eus[k], ddn.expected_utility(m, x), rtol=1e-6, atol=1e-5)
        a, v = ddn.select_action(m, x)
        np.testing.assert_array_equal(acts[k], a)
        np.testing.assert_allclose(meus[k], v, rtol=1e-6)
        np.testing.assert_allclose(joints[k], ddn.predictive_joint(m, xs[k], jnp.array([2, 9])),
                                   rtol=1e-6, atol=1e-9)
