"""Noisy sensors and actuators (issue #24 item 1, env.sensor_noise / env.actuator_noise).

Noise 0 runs the noiseless world's code (the same static world object, so the same compiled step);
the actuator noise has the configured SD and leaves the agent's chosen category alone; the sensor
noise moves D and HA by about the configured number of bins and never touches BT or TVF.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import acslwl_jax as ax
from acslwl_jax import config as config_lib
from acslwl_jax import params as params_lib
from acslwl_jax.engine import epoch, worlds
from acslwl_jax.engine.worlds import detour
from acslwl_jax.model import env as env_lib
from acslwl_jax.model import spaces


def _cfg(**env):
    return config_lib.load_config({"env": env})


def test_zero_noise_is_the_noiseless_world():
    cfg = _cfg()
    static = params_lib.phase2_static(cfg)
    assert (static.sensor_noise, static.actuator_noise) == (0.0, 0.0)
    world, _ = epoch.world_of(static, params_lib.phase2_params(cfg))
    assert world is detour.DETOUR  # the same static object: the same compiled step, bit for bit
    noisy = params_lib.phase2_static(_cfg(sensor_noise=0.5, actuator_noise=0.25))
    world, _ = epoch.world_of(noisy, params_lib.phase2_params(cfg))
    assert world == detour.Detour(sensor_noise=0.5, actuator_noise=0.25)


@pytest.mark.parametrize(("key", "value"), [("env.sensor_noise", -0.1), ("env.actuator_noise", 11.0)])
def test_bad_noise_names_the_key_and_the_range(key, value):
    group, name = key.split(".")
    with pytest.raises(config_lib.ConfigError, match=key.replace(".", r"\.")):
        _cfg(**{name: value})


def _steps(world, n=4000, seed=0):
    """``n`` independent first steps from the start with action (SF=2, SA=5), no fence in the way."""
    params = env_lib.make_env_params(barrier=False)
    keys = jax.random.split(jax.random.PRNGKey(seed), n)

    def one(k):
        k_reset, k_step = jax.random.split(k)
        x0, state = world.reset(k_reset, params)
        x1, new_state, info = world.step(k_step, state, jnp.asarray([2, 5], jnp.int32), params)
        obs = env_lib.observe(new_state, params)
        return x0, x1, new_state.pos - state.pos, info.action_value, obs.tactile, obs.visual

    return jax.jit(jax.vmap(one))(keys)


def test_actuator_noise_has_its_sd_and_the_agent_keeps_its_category():
    sigma = 0.2
    x0_a, x1_a, move_a, value_a, *_ = _steps(detour.DETOUR)
    x0_b, x1_b, move_b, value_b, *_ = _steps(detour.Detour(actuator_noise=sigma))
    # the same keys draw the same category values; the noisy world moves by value + noise (clipped)
    lo, hi = spaces.SF_EDGES[2], spaces.SF_EDGES[3]
    sf = np.asarray(value_a)[:, 0]
    assert np.all((sf >= lo) & (sf < hi))  # SF = 2 drawn inside [1.0, 1.5) without noise
    d = np.asarray(move_b)[:, 0] - np.asarray(move_a)[:, 0]  # orientation 0: forward is +x
    assert abs(d.mean()) < 4 * sigma / np.sqrt(len(d))
    assert d.std() == pytest.approx(sigma, rel=0.08)
    np.testing.assert_array_equal(np.asarray(x0_a), np.asarray(x0_b))  # no sensor noise: the same start


def test_sensor_noise_moves_d_and_ha_by_bins_and_never_bt_or_tvf():
    base = _steps(detour.DETOUR, seed=3)
    noisy = _steps(detour.Detour(sensor_noise=1.0), seed=3)
    x1_a, x1_b = np.asarray(base[1]), np.asarray(noisy[1])
    np.testing.assert_array_equal(np.asarray(base[2]), np.asarray(noisy[2]))  # the world moves the same
    assert (x1_a[:, 0] != x1_b[:, 0]).mean() > 0.3  # one bin SD: D often read in another bin
    assert (x1_a[:, 1] != x1_b[:, 1]).mean() > 0.3
    assert np.abs(x1_a[:, 0] - x1_b[:, 0]).max() <= 4
    np.testing.assert_array_equal(x1_a[:, 2:], x1_b[:, 2:])  # BT and TVF exact
    small = _steps(detour.Detour(sensor_noise=0.05), seed=3)
    assert (np.asarray(small[1])[:, :2] != x1_a[:, :2]).mean() < (x1_a[:, :2] != x1_b[:, :2]).mean()


def test_a_noisy_run_end_to_end():
    tiny = {"experiment": {"n_seeds": 8, "t_max": 15, "max_epochs": 2, "control": "none"},
            "em": {"max_iters": 5}, "output": {"trace_seeds": 0}}
    res = ax.run(config={**tiny, "env": {"sensor_noise": 0.5, "actuator_noise": 0.3}})
    seeds = res.seeds
    assert len(seeds) == 16 and np.isfinite(seeds.select_dtypes("number").to_numpy(float)).all()
    assert res.config.env.sensor_noise == 0.5 and res.config.env.actuator_noise == 0.3
    assert worlds.world_of("detour") is detour.DETOUR
    quiet = ax.run(config=tiny).seeds  # the noise reaches the run: other trajectories, same seeds
    cols = ["steps", "bumps", "mean_forward"]
    assert not seeds[cols].equals(quiet[cols])
    np.testing.assert_array_equal(seeds["seed"].to_numpy(), quiet["seed"].to_numpy())
