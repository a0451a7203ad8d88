"""Tests of acslwl_jax.model.utility: utility formula, energy, static grouping by utility value."""

import itertools
import math
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax.model import utility as u

STATES = np.array(list(itertools.product(range(5), range(11), range(2), range(2))), np.int32)
ACTIONS = np.array(list(itertools.product(range(5), range(11))), np.int32)


def _base_ref(d, ha, bt, tvf):
    """Base utility straight from SPEC §2."""
    return -10.0 if bt == 1 else -2.0 * d - abs(ha - 5) + 10.0 * tvf


def _energy_ref(sf, sa):
    return (1.0 + 0.1 * math.sqrt(sf)) + (1.0 + 0.1 * math.sqrt(abs(sa - 5)))


@pytest.mark.parametrize(
    "x, value",
    [
        ((0, 5, 0, 1), 10.0),  # at the target, facing it, target visible
        ((0, 5, 0, 0), 0.0),
        ((4, 0, 0, 0), -13.0),  # the worst non-bump outcome
        ((1, 3, 0, 1), 6.0),
        ((2, 7, 1, 1), -10.0),  # bump: everything else ignored
        ((0, 5, 1, 1), -10.0),
        ((4, 3, 0, 0), -10.0),  # a non-bump outcome with the bump's value
    ],
)
def test_base_utility_hand_picked(x, value):
    assert float(u.base_utility(jnp.array(x))) == value
    assert u.BASE_UTILITY_TABLE[x] == value


def test_base_utility_table_matches_formula_and_function():
    ref = np.array([_base_ref(*s) for s in STATES]).reshape(5, 11, 2, 2)
    np.testing.assert_array_equal(u.BASE_UTILITY_TABLE, ref)
    np.testing.assert_array_equal(np.asarray(u.base_utility(STATES)).reshape(5, 11, 2, 2), ref)
    assert u.BASE_UTILITY_TABLE.shape == (5, 11, 2, 2)


def test_energy_values():
    np.testing.assert_allclose(u.energy_forward(jnp.arange(5)), 1 + 0.1 * np.sqrt(np.arange(5)),
                               rtol=1e-6)
    np.testing.assert_allclose(u.energy_aside(jnp.arange(11)),
                               1 + 0.1 * np.sqrt(np.abs(np.arange(11) - 5)), rtol=1e-6)
    assert float(u.energy_forward(0)) == 1.0 and float(u.energy_aside(5)) == 1.0
    # E_SA is symmetric around SA = 5 exactly (equal energies give exact EU ties).
    ea = np.asarray(u.energy_aside(jnp.arange(11)))
    np.testing.assert_array_equal(ea, ea[::-1])
    ref = np.array([_energy_ref(*a) for a in ACTIONS])
    np.testing.assert_allclose(u.energy(ACTIONS), ref, rtol=1e-6)
    np.testing.assert_allclose(u.ENERGY_TABLE.reshape(-1), ref, rtol=1e-12)


def test_utility_is_base_minus_energy_for_every_action():
    x = STATES[:, None, :]  # (220, 1, 4)
    a = ACTIONS[None, :, :]  # (1, 55, 2)
    got = np.asarray(jax.jit(u.utility)(x, a))  # (220, 55)
    ref = np.array([[_base_ref(*s) - _energy_ref(*ac) for ac in ACTIONS] for s in STATES])
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-5)


def test_grouping_is_exactly_equal_base_utility():
    values, group, table = u.UTILITY_VALUES, u.UTILITY_GROUP, u.BASE_UTILITY_TABLE
    assert group.shape == (5, 11, 2, 2) and group.dtype == np.int32
    assert u.N_UTILITY_GROUPS == len(values) == len(np.unique(table)) == 24
    assert np.all(np.diff(values) > 0)  # sorted, distinct
    np.testing.assert_array_equal(values[group], table)
    g, t = group.reshape(-1), table.reshape(-1)
    np.testing.assert_array_equal(g[:, None] == g[None, :], t[:, None] == t[None, :])
    assert set(np.unique(g)) == set(range(u.N_UTILITY_GROUPS))
    # BT'=1 outcomes are one outcome of U together with the BT'=0 outcomes of value -10.
    minus10 = group[4, 3, 0, 0]
    assert np.all(group[:, :, 1, :] == minus10)
    assert values[minus10] == -10.0


def test_utility_group_function():
    got = np.asarray(jax.jit(u.utility_group)(STATES))
    np.testing.assert_array_equal(got, u.UTILITY_GROUP.reshape(-1))
    assert int(u.utility_group(jnp.array([0, 5, 0, 1]))) == u.N_UTILITY_GROUPS - 1


def test_utility_values_per_action():
    for a in [(0, 5), (4, 0), (2, 7)]:
        got = np.asarray(u.utility_values(jnp.array(a)))
        np.testing.assert_allclose(got, u.UTILITY_VALUES - _energy_ref(*a), rtol=1e-6)


def test_utility_distribution_matches_bruteforce_grouping():
    rng = np.random.default_rng(0)
    joint = rng.dirichlet(np.full(220, 0.3)).reshape(5, 11, 2, 2)
    by_value = defaultdict(float)
    for s in STATES:
        by_value[_base_ref(*s)] += joint[tuple(s)]
    ref = np.array([by_value[v] for v in u.UTILITY_VALUES])
    fn = jax.jit(u.utility_distribution)
    got = np.asarray(fn(jnp.asarray(joint, jnp.float32)))
    assert got.shape == (u.N_UTILITY_GROUPS,) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-6)
    np.testing.assert_allclose(got.sum(), 1.0, atol=1e-6)
    # Leading batch axes.
    batch = np.stack([joint, np.full((5, 11, 2, 2), 1 / 220)])
    got_b = np.asarray(fn(jnp.asarray(batch, jnp.float32)))
    np.testing.assert_allclose(got_b[0], ref, atol=1e-6)
    counts = np.bincount(u.UTILITY_GROUP.reshape(-1), minlength=u.N_UTILITY_GROUPS)
    np.testing.assert_allclose(got_b[1], counts / 220, atol=1e-6)


def test_utility_distribution_keeps_float64():
    with jax.enable_x64(True):
        joint = jnp.full((5, 11, 2, 2), 1 / 220, dtype=jnp.float64)
        out = u.utility_distribution(joint)
        assert out.dtype == jnp.float64
        np.testing.assert_allclose(float(out.sum()), 1.0, rtol=1e-14)


def test_factorised_utility_distribution_equals_grouped_joint():
    """P_U by convolution of the per-variable terms == the 220-state joint grouped by utility."""
    keys = jax.random.split(jax.random.PRNGKey(11), 4 * 20).reshape(20, 4, -1)
    for k in keys:
        ps = [jax.random.dirichlet(k[i], jnp.full(n, 0.7)) for i, n in enumerate((5, 11, 2, 2))]
        joint = (ps[0][:, None, None, None] * ps[1][None, :, None, None]
                 * ps[2][None, None, :, None] * ps[3][None, None, None, :])
        np.testing.assert_allclose(np.asarray(u.utility_distribution_factorised(*ps)),
                                   np.asarray(u.utility_distribution(joint)), atol=1e-6)
