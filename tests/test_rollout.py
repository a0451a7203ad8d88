"""One-epoch rollout: shapes, finiteness, masks after the episode ends, batch independence."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax.engine import batching, rollout
from acslwl_jax.engine.worlds import detour
from acslwl_jax.model import ddn, env

T_MAX = 40


@pytest.fixture(scope="module")
def setup():
    params = rollout.make_rollout_params(env.EnvParams())
    model = ddn.paper_prior()
    one = batching.blocked(lambda key: rollout.rollout(key, detour.DETOUR, params.env, model, params, T_MAX))
    run = jax.jit(lambda k: one((k,)))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(jnp.arange(64))
    return params, model, run, keys


def test_shapes_and_finiteness(setup):
    _, _, run, keys = setup
    tr = run(keys)
    chex.assert_shape(tr.pos, (64, T_MAX, 2))
    chex.assert_shape(tr.x, (64, T_MAX, 4))
    chex.assert_shape(tr.c_s, (64, T_MAX, 4))
    chex.assert_shape(tr.c_u, (64, T_MAX))
    chex.assert_tree_all_finite(tr)
    assert np.all((np.asarray(tr.ip_hv) >= 0) & (np.asarray(tr.ip_hv) <= 1))
    assert np.all(np.asarray(tr.c_s) >= 0)


def test_positions_chain_and_first_step_from_start(setup):
    _, _, run, keys = setup
    tr = jax.device_get(run(keys))
    np.testing.assert_allclose(tr.pos[:, 0], np.tile([1.0, 7.5], (64, 1)))
    np.testing.assert_allclose(tr.pos[:, 1:], tr.pos_next[:, :-1])


def test_masks_after_episode_end(setup):
    """Once the target is reached the remaining steps are inactive and the agent no longer moves."""
    params, model, _, keys = setup
    far = rollout.make_rollout_params(env.make_env_params(barrier=False))
    tr = jax.device_get(jax.vmap(lambda k: rollout.rollout(k, detour.DETOUR, far.env, model, far, T_MAX))(keys[:8]))
    assert tr.reached.any(), "without the fence the MEU agent should reach the target within 40 steps"
    for i in range(8):
        if not tr.reached[i].any():
            continue
        end = int(np.argmax(tr.reached[i]))
        assert tr.active[i, : end + 1].all()
        assert not tr.active[i, end + 1 :].any()
        frozen = np.broadcast_to(tr.pos_next[i, end], tr.pos[i, end + 1 :].shape)
        np.testing.assert_allclose(tr.pos[i, end + 1 :], frozen)
        assert not tr.bumped[i, end + 1 :].any()
        assert not tr.latent[i, end + 1 :].any()


def test_seed_alone_equals_seed_in_batch(setup):
    """A seed's block (its LANES-aligned neighbours only) gives the same bits as the batch of 64."""
    params, model, run, keys = setup
    batch = jax.device_get(run(keys))
    lanes = batching.LANES
    alone = jax.device_get(run(keys[lanes:2 * lanes]))
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(batch), strict=True):
        np.testing.assert_array_equal(a[17], b[lanes + 17])


def test_fence_blocks_straight_walk(setup):
    """With the paper prior the agent walks forward and meets the fence: some bumps occur."""
    _, _, run, keys = setup
    tr = jax.device_get(run(keys))
    assert tr.bumped.any()
    # the agent square never overlaps the fence: no centre with x in (3.875, 5.125) above y = 1.125
    x, y = tr.pos_next[..., 0], tr.pos_next[..., 1]
    inside = (x > 3.875 + 1e-5) & (x < 5.125 - 1e-5) & (y > 1.125 + 1e-5)
    assert not inside.any()
