"""The prior family (issue #15): every constant of the appendix prior and of the utility is a key.

Defaults reproduce the paper's tables bit for bit; other values change exactly the entries they
name; out-of-range values are one-line ConfigErrors; the utility grouping follows the weights.
"""

import hashlib
import itertools
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax import params
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.engine import rollout
from acslwl_jax.model import ddn
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import utility as u

# SHA-256 of the four float64 appendix tables (D, HA, BT, TVF) as built by ddn._paper_prior_np before
# the prior family existed (main at 4e9339c); the defaults must keep them bit-identical.
PAPER_DIGEST = {
    0.2: "8aec067d65b37cf7c39db9d522794e466774e3042144b4f5223616e97aa18bb2",
    0.65: "9d6d682a0984d41b08996d910250be2509279c893adc39da816d034eaa6f8ef0",
}


def _digest(tables) -> str:
    h = hashlib.sha256()
    for t in tables:
        h.update(np.ascontiguousarray(t, np.float64).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("p", sorted(PAPER_DIGEST))
def test_default_constants_reproduce_the_paper_tables_bit_for_bit(p):
    assert _digest(ddn._paper_prior_np(p)) == PAPER_DIGEST[p]
    assert _digest(ddn._paper_prior_np(ddn.PriorConstants(p=p))) == PAPER_DIGEST[p]
    a, b = ddn.paper_prior(p), ddn.paper_prior(ddn.PriorConstants(p=p))
    for x, y in zip(a.cpts, b.cpts, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_config_defaults_give_the_paper_prior_and_utility():
    cfg = load_config()
    assert params.prior_constants(cfg) == ddn.PAPER_PRIOR
    assert params.utility_weights(cfg) == u.PAPER_UTILITY
    for x, y in zip(params.paper_prior(cfg).cpts, ddn.paper_prior().cpts, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bt_constants_change_exactly_their_entries():
    k = ddn.PriorConstants(l_left=0.1, l_straight=0.2, l_right=0.3, c_straight=0.7, c_aside=0.8)
    t = ddn._paper_prior_np(k)[2]  # (2, 2, 5, 11)
    sa = np.arange(11)
    np.testing.assert_allclose(t[0, 1], np.where(sa < 5, 0.1, np.where(sa == 5, 0.2, 0.3))[None].repeat(5, 0))
    np.testing.assert_allclose(t[0, 0], np.where(sa == 5, 0.7, 0.8)[None].repeat(5, 0))
    np.testing.assert_allclose(t.sum(axis=0), 1.0)
    paper = ddn._paper_prior_np(0.2)
    for i in (0, 1, 3):  # the other tables are untouched
        np.testing.assert_array_equal(ddn._paper_prior_np(k)[i], paper[i])


def test_d_up_moves_mass_from_stay_to_one_bin_farther():
    t = ddn._paper_prior_np(ddn.PriorConstants(d_up=0.25))[0]  # (5, 5, 5, 11)
    sf = np.arange(5)[:, None]
    for j in (1, 2, 3):
        np.testing.assert_allclose(t[j + 1, j], 0.25)
        np.testing.assert_allclose(t[j, j], 1 - sf / 6 - 0.25 + 0 * t[j, j])
        np.testing.assert_allclose(t[j - 1, j], sf / 6 + 0 * t[j, j])
    np.testing.assert_allclose(t[3, 4], sf / 6 + 0 * t[3, 4])  # no bin above 4: stay keeps 1 - SF/6
    np.testing.assert_allclose(t[1, 0], 0.0001 + 0.9999 * 0.25)
    np.testing.assert_allclose(t.sum(axis=0), 1.0, atol=1e-12)
    ddn.check_ddn(ddn.paper_prior(ddn.PriorConstants(d_up=1 / 3)))


@pytest.mark.parametrize("key, value", [
    ("agent.l_left", 1.2), ("agent.l_right", -0.1), ("agent.c_aside", float("nan")),
    ("agent.c_straight", 2.0), ("agent.l_straight", -1.0), ("agent.d_up", 0.4),
    ("utility.depth", 1.0), ("utility.heading", 0.5), ("utility.tvf", -1.0),
    ("utility.bump", 1000.0), ("utility.energy_scale", -0.1),
])
def test_out_of_range_constants_are_config_errors(key, value):
    with pytest.raises(ConfigError) as err:
        load_config(overrides={key: value})
    assert key in str(err.value) and "\n" not in str(err.value)


def test_prior_constants_validate_on_their_own():
    with pytest.raises(ValueError, match=r"agent\.d_up"):
        ddn.PriorConstants(d_up=0.5)


def _bruteforce_grouping(w: u.Utility, joint: np.ndarray) -> dict:
    by_value = defaultdict(float)
    for d, ha, bt, tvf in itertools.product(range(5), range(11), range(2), range(2)):
        v = w.bump if bt else w.depth * d + w.heading * abs(ha - 5) + w.tvf * tvf
        by_value[round(v, 9)] += joint[d, ha, bt, tvf]
    return by_value


@pytest.mark.parametrize("w", [u.PAPER_UTILITY, u.Utility(depth=-3.0, heading=-0.5, tvf=4.0, bump=-7.25),
                               u.Utility(depth=-1.0, heading=-1.0, tvf=1.0, bump=-2.0, energy_scale=0.3)])
def test_grouping_follows_the_weights(w):
    rng = np.random.default_rng(3)
    ps = [rng.dirichlet(np.full(n, 0.6)) for n in (5, 11, 2, 2)]
    joint = np.einsum("a,b,c,d->abcd", *ps)
    ref = _bruteforce_grouping(w, joint)
    tables = w.tables()
    assert list(tables.values) == sorted(ref)
    np.testing.assert_allclose(np.asarray(u.utility_distribution(jnp.asarray(joint), w)),
                               [ref[v] for v in tables.values], atol=1e-6)
    fact = u.utility_distribution_factorised(*(jnp.asarray(p, jnp.float32) for p in ps), w=w)
    np.testing.assert_allclose(np.asarray(fact), [ref[v] for v in tables.values], atol=1e-6)
    e = w.energy_scale
    np.testing.assert_allclose(tables.energy, 2 + e * np.sqrt(np.arange(5))[:, None]
                               + e * np.sqrt(np.abs(np.arange(11) - 5))[None, :])


def test_expected_utility_uses_the_weights():
    """EU under other weights equals the brute-force sum over the 220 outcomes."""
    w = u.Utility(depth=-3.0, heading=-0.5, tvf=4.0, bump=-7.25, energy_scale=0.3)
    model = ddn.paper_prior(0.5)
    x = jnp.array([3, 4, 1, 0])
    eu = np.asarray(ddn.expected_utility(model, x, w))
    states = np.array(list(itertools.product(range(5), range(11), range(2), range(2))))
    for sf, sa in [(0, 5), (4, 0), (2, 9)]:
        joint = np.asarray(ddn.predictive_joint(model, x, jnp.array([sf, sa]))).reshape(-1)
        util = np.asarray(u.utility(states, np.array([sf, sa]), w))
        assert eu[sf, sa] == pytest.approx(float(joint @ util), abs=1e-4)
    assert not np.allclose(eu, np.asarray(ddn.expected_utility(model, x)))


def test_utility_weights_are_static_in_rollout_params():
    """Weights travel in RolloutParams as static data: no leaves, and a new value recompiles."""
    params = rollout.make_rollout_params(env_lib.EnvParams())
    other = params._replace(utility=u.Utility(tvf=5.0))
    assert len(jax.tree.leaves(params)) == len(jax.tree.leaves(other))
    assert jax.tree.structure(params) != jax.tree.structure(other)


def test_zero_mass_zero_is_the_paper_prior_bit_for_bit():
    """agent.zero_mass = 0 (the default) leaves every table of the paper prior untouched."""
    for p in sorted(PAPER_DIGEST):
        assert _digest(ddn._paper_prior_np(ddn.PriorConstants(p=p, zero_mass=0.0))) == PAPER_DIGEST[p]
    cfg = load_config(overrides={"agent.zero_mass": 0.0})
    for x, y in zip(params.paper_prior(cfg).cpts, ddn.paper_prior().cpts, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("d_up", [0.0, 0.1])
def test_zero_mass_smooths_exactly_the_zero_cells_of_d_and_ha(d_up):
    a = 0.03
    base = ddn._paper_prior_np(ddn.PriorConstants(d_up=d_up))
    smooth = ddn._paper_prior_np(ddn.PriorConstants(d_up=d_up, zero_mass=a))
    for i in (0, 1):  # D and HA: zero cells get a / (1 + a n0), the others are divided by 1 + a n0
        t, s = base[i], smooth[i]
        n0 = (t == 0).sum(axis=0, keepdims=True)
        assert n0.max() > 0
        np.testing.assert_allclose(s, np.where(t == 0, a, t) / (1.0 + a * n0), rtol=1e-12)
        np.testing.assert_allclose(s.sum(axis=0), 1.0, atol=1e-12)
        assert s.min() > 0
    for i in (2, 3):  # BT and TVF are not smoothed
        np.testing.assert_array_equal(smooth[i], base[i])
    ddn.check_ddn(ddn.paper_prior(ddn.PriorConstants(d_up=d_up, zero_mass=a)))
    cfg = load_config(overrides={"agent.zero_mass": a, "agent.d_up": d_up})
    np.testing.assert_allclose(np.asarray(params.paper_prior(cfg).cpts[0][..., 0]), smooth[0], rtol=1e-6)


@pytest.mark.parametrize("overrides", [{"agent.zero_mass": -0.01}, {"agent.zero_mass": 1.5},
                                       {"agent.zero_mass": 0.02, "agent.initial_ddn": "learned"}])
def test_zero_mass_is_validated(overrides):
    with pytest.raises(ConfigError) as err:
        load_config(overrides=overrides)
    assert "agent.zero_mass" in str(err.value) and "\n" not in str(err.value)
