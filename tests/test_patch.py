"""A second latent cause in the detour world (issue #24 item 2, ``env.patch``): an invisible box where
forward steps are shortened by ``env.patch_factor``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax import config as config_lib
from acslwl_jax import params as params_lib
from acslwl_jax.engine import epoch, experiment
from acslwl_jax.engine.worlds import detour
from acslwl_jax.model import env as env_lib

BOX = (0.5, 5.5, 3.0, 9.5)


def _moves(world, start, n=200, action=(3, 5)):
    """``n`` first steps from ``start`` (no fence): displacement, action value sent, the world's latent."""
    params = env_lib.make_env_params(barrier=False, start=start)
    keys = jax.random.split(jax.random.PRNGKey(3), n)

    def one(k):
        _, state = world.reset(k, params)
        _, new, info = world.step(k, state, jnp.asarray(action, jnp.int32), params)
        return new.pos - state.pos, info.action_value, info.latent

    return jax.jit(jax.vmap(one))(keys)


def test_the_patch_shortens_forward_steps_inside_it_only():
    plain = detour.Detour()
    patch = detour.Detour(patch_box=BOX, patch_factor=0.3)
    inside, outside = (2.0, 7.5), (3.5, 7.5)
    d0, v0, l0 = _moves(plain, inside)
    d1, v1, l1 = _moves(patch, inside)
    np.testing.assert_array_equal(v0, v1)  # the agent sends the same values (same keys) ...
    np.testing.assert_allclose(d1[:, 0], 0.3 * d0[:, 0], rtol=1e-6)  # ... the world carries out 30 % forward
    np.testing.assert_array_equal(d1[:, 1], d0[:, 1])  # Step Aside untouched
    assert bool(np.all(l1)) and not bool(np.any(l0))  # the world's latent marks the patch's steps
    d2, _, l2 = _moves(patch, outside)  # a step starting outside the box is the paper's step
    d3, _, _ = _moves(plain, outside)
    np.testing.assert_array_equal(d2, d3)
    assert not bool(np.any(l2))


def _run(**env):
    cfg = config_lib.load_config(overrides={"experiment.n_seeds": 32, "experiment.t_max": 25,
                                            "experiment.max_epochs": 2, "em.max_iters": 5, "output.trace_seeds": 2,
                                            **{f"env.{k}": v for k, v in env.items()}})
    static, phase_params, spec = params_lib.phase2_inputs(cfg)
    return static, experiment.run_phase2(static, phase_params, spec, prior=params_lib.paper_prior(cfg),
                                         control_params=params_lib.control_params(cfg, phase_params))


def test_a_patch_outside_the_arena_changes_nothing():
    static_a, a = _run()
    static_b, b = _run(patch=True, patch_box=[-5.0, -5.0, -1.0, -1.0])
    assert static_a.patch_box is None and static_b.patch_box == (-5.0, -5.0, -1.0, -1.0)
    assert epoch.world_of(static_b, params_lib.phase2_params(config_lib.load_config()))[0] != \
        detour.DETOUR  # the patched world really ran
    for name in a.summary._fields:
        np.testing.assert_array_equal(getattr(a.summary, name), getattr(b.summary, name), err_msg=name)
        np.testing.assert_array_equal(getattr(a.control, name), getattr(b.control, name), err_msg=name)
    for name in a.traces._fields:
        np.testing.assert_array_equal(getattr(a.traces, name), getattr(b.traces, name), err_msg=name)


def test_a_patch_on_the_way_is_met_and_marked_in_the_trace():
    _, run = _run(patch=True)
    world_latent = np.asarray(run.traces.world_latent) & np.asarray(run.traces.active)
    assert world_latent[:, 0, 0].all()  # the default box holds the start: step 0 of every epoch is patched
    _, plain = _run()
    assert not np.asarray(plain.traces.world_latent).any()


@pytest.mark.parametrize(("key", "value"), [("patch_box", [3.0, 0.0, 1.0, 1.0]), ("patch_box", [1.0, 2.0]),
                                            ("patch_factor", 1.5), ("patch_factor", -0.1)])
def test_bad_patch_names_the_key(key, value):
    with pytest.raises(config_lib.ConfigError, match=rf"env\.{key}"):
        config_lib.load_config({"env": {key: value}})
