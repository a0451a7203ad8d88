"""Tests of the discretisation (SPEC §1 "Discretisation"): bins, action categories, flat index."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acslwl_jax.model import env, spaces

P = env.EnvParams()
DTYPE = jnp.result_type(float)
sample_j = jax.jit(jax.vmap(spaces.action_to_continuous))


def test_constants():
    assert spaces.OBS_CARDS == (5, 11, 2, 2)
    assert (spaces.N_D, spaces.N_HA, spaces.N_BT, spaces.N_TVF) == (5, 11, 2, 2)
    assert (spaces.N_SF, spaces.N_SA) == (5, 11)
    np.testing.assert_array_equal(spaces.SF_EDGES, [0, 0.5, 1, 1.5, 2, 2.5])
    np.testing.assert_array_equal(
        spaces.SA_EDGES, [-2.5, -2.1, -1.6, -1.1, -0.7, -0.2, 0.2, 0.7, 1.1, 1.6, 2.1, 2.5])
    assert isinstance(spaces.SF_EDGES, np.ndarray) and len(spaces.HA_EDGES) == 12
    np.testing.assert_allclose(spaces.HA_EDGES[[0, -1]], [-math.pi, math.pi])


def test_d_max():
    np.testing.assert_allclose(spaces.d_max(P), math.sqrt(10.0**2 + 15.0**2), rtol=1e-6)
    np.testing.assert_allclose(spaces.d_max(env.make_env_params(width=3.0, height=4.0)), 5.0)


def test_depth_bins_at_edges():
    edges = spaces.depth_edges(P)
    assert edges[0] == 0.0 and edges[-1] == spaces.d_max(P)
    got = jax.jit(spaces.discretize_depth)(edges, P)
    np.testing.assert_array_equal(got, [0, 1, 2, 3, 4, 4])  # each edge opens its bin; d_max last
    below = jnp.nextafter(edges[1:-1], -jnp.inf)
    np.testing.assert_array_equal(spaces.discretize_depth(below, P), [0, 1, 2, 3])
    np.testing.assert_array_equal(spaces.discretize_depth(jnp.asarray([-1.0, 100.0]), P), [0, 4])
    mids = (edges[:-1] + edges[1:]) / 2
    np.testing.assert_array_equal(spaces.discretize_depth(mids, P), np.arange(5))
    assert spaces.discretize_depth(jnp.asarray(9.0), P).dtype == jnp.int32
    # the start: D = 9, 5 * 9 / d_max = 2.496 -> bin 2
    assert int(spaces.discretize_depth(9.0, P)) == 2


def test_heading_bins():
    edges = jnp.asarray(spaces.HA_EDGES, DTYPE)
    got = jax.jit(spaces.discretize_heading)(edges)
    np.testing.assert_array_equal(got, list(range(11)) + [10])  # -pi in bin 0, pi in bin 10
    centres = (edges[:-1] + edges[1:]) / 2
    np.testing.assert_array_equal(spaces.discretize_heading(centres), np.arange(11))
    assert int(spaces.discretize_heading(0.0)) == 5
    assert int(spaces.discretize_heading(math.pi / 11 - 1e-4)) == 5
    assert int(spaces.discretize_heading(-math.pi / 11 + 1e-4)) == 5
    assert int(spaces.discretize_heading(-math.pi / 11 - 1e-4)) == 4
    assert int(spaces.discretize_heading(math.pi / 11 + 1e-4)) == 6


def test_heading_wraps():
    centres = (spaces.HA_EDGES[:-1] + spaces.HA_EDGES[1:]) / 2
    for shift in (2 * math.pi, -2 * math.pi, 4 * math.pi):
        got = spaces.discretize_heading(jnp.asarray(centres + shift, DTYPE))
        np.testing.assert_array_equal(got, np.arange(11))
    assert int(spaces.discretize_heading(1.5 * math.pi)) == int(spaces.discretize_heading(
        -0.5 * math.pi))


def test_discretize_observation():
    obs = env.observe(env.reset(None, P), P)  # D = 9, HA = 0, BT = 0, TVF = 0
    x = jax.jit(spaces.discretize_observation)(obs, P)
    assert x.dtype == jnp.int32 and x.shape == (4,)
    np.testing.assert_array_equal(x, [2, 5, 0, 0])
    near = env.observe(env.EnvState(jnp.asarray([9.0, 7.0]), 0, False, 0), P)
    np.testing.assert_array_equal(spaces.discretize_observation(near, P), [0, 6, 0, 1])
    fence = env.observe(env.EnvState(jnp.asarray([3.875, 7.5]), 0, False, 0), P)
    np.testing.assert_array_equal(spaces.discretize_observation(fence, P), [1, 5, 1, 0])
    batch = jax.vmap(env.observe, in_axes=(0, None))(
        env.EnvState(jnp.asarray([[1.0, 7.5], [9.0, 7.0]]), jnp.zeros(2, jnp.int32),
                     jnp.zeros(2, bool), jnp.zeros(2, jnp.int32)), P)
    np.testing.assert_array_equal(spaces.discretize_observation(batch, P), [[2, 5, 0, 0],
                                                                          [0, 6, 0, 1]])


def _all_categories():
    sf, sa = np.meshgrid(np.arange(5), np.arange(11), indexing="ij")
    return np.stack([sf.ravel(), sa.ravel()], 1).astype(np.int32)  # (55, 2)


def test_action_sampling_stays_in_every_category():
    cats = np.tile(_all_categories(), (400, 1))  # 22,000 draws, every category 400 times
    keys = jax.random.split(jax.random.key(7), len(cats))
    vals = np.asarray(sample_j(keys, jnp.asarray(cats)))
    assert vals.dtype == DTYPE and vals.shape == (len(cats), 2)
    sf_lo = np.asarray(spaces.SF_EDGES, DTYPE)
    sa_lo = np.asarray(spaces.SA_EDGES, DTYPE)
    assert np.all(vals[:, 0] >= sf_lo[cats[:, 0]]) and np.all(vals[:, 0] < sf_lo[cats[:, 0] + 1])
    assert np.all(vals[:, 1] >= sa_lo[cats[:, 1]]) and np.all(vals[:, 1] < sa_lo[cats[:, 1] + 1])
    # roughly uniform inside each interval: the mean of each SA category is near its centre
    for c in range(11):
        v = vals[cats[:, 1] == c, 1]
        width = spaces.SA_EDGES[c + 1] - spaces.SA_EDGES[c]
        assert abs(v.mean() - (spaces.SA_EDGES[c] + spaces.SA_EDGES[c + 1]) / 2) < 0.1 * width
        assert v.max() - v.min() > 0.9 * width
    # round trip: the category of each draw is the category drawn from
    back = np.asarray(jax.jit(spaces.continuous_to_action)(jnp.asarray(vals)))
    np.testing.assert_array_equal(back, cats)


def test_action_keys_matter_and_components_use_separate_keys():
    a = jnp.asarray([2, 5], jnp.int32)
    v1 = spaces.action_to_continuous(jax.random.key(1), a)
    v2 = spaces.action_to_continuous(jax.random.key(2), a)
    assert not np.array_equal(np.asarray(v1), np.asarray(v2))
    np.testing.assert_array_equal(v1, spaces.action_to_continuous(jax.random.key(1), a))
    # the two components are not the same uniform draw rescaled
    u = (np.asarray(v1) - [1.0, -0.2]) / [0.5, 0.4]
    assert abs(u[0] - u[1]) > 1e-6


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sf=st.integers(0, 4), sa=st.integers(0, 10))
def test_round_trip_property(seed, sf, sa):
    keys = jax.random.split(jax.random.key(seed), 4)
    cats = jnp.tile(jnp.asarray([[sf, sa]], jnp.int32), (4, 1))
    back = spaces.continuous_to_action(sample_j(keys, cats))
    np.testing.assert_array_equal(back, cats)


def test_continuous_to_action_edges():
    vals = jnp.asarray([[0.0, -2.5], [0.5, -2.1], [2.5, 2.5], [2.4999, 2.4999], [1.0, 0.0],
                        [0.4999, 0.1999], [2.0, 0.2]], DTYPE)
    np.testing.assert_array_equal(spaces.continuous_to_action(vals),
                                  [[0, 0], [1, 1], [4, 10], [4, 10], [2, 5], [0, 5], [4, 6]])
    edges_sa = jnp.asarray(spaces.SA_EDGES, DTYPE)
    got = spaces.continuous_to_action(jnp.stack([jnp.zeros(12, DTYPE), edges_sa], 1))[:, 1]
    np.testing.assert_array_equal(got, list(range(11)) + [10])


@pytest.mark.parametrize("i", range(55))
def test_flat_unflat(i):
    sf, sa = spaces.unflat_action(i)
    assert 0 <= sf < 5 and 0 <= sa < 11 and spaces.flat_action(sf, sa) == i


def test_flat_unflat_arrays():
    cats = jnp.asarray(_all_categories())
    flat = spaces.flat_action(cats[:, 0], cats[:, 1])
    np.testing.assert_array_equal(flat, np.arange(55))
    sf, sa = jax.jit(spaces.unflat_action)(flat)
    np.testing.assert_array_equal(jnp.stack([sf, sa], 1), cats)


def test_works_under_x64():
    with jax.enable_x64(True):
        v = spaces.action_to_continuous(jax.random.key(0), jnp.asarray([4, 10]))
        assert v.dtype == jnp.float64
        np.testing.assert_array_equal(spaces.continuous_to_action(v), [4, 10])
        p = env.make_env_params()
        np.testing.assert_array_equal(spaces.discretize_depth(spaces.depth_edges(p), p),
                                      [0, 1, 2, 3, 4, 4])
