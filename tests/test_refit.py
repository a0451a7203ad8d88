"""``em.refit_every = K``: the model refitted and the policy rebuilt every K steps of an epoch with the
hidden variable (issue #25 item 2; engine/epoch.py ``refit_rollout``)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acslwl_jax import params as params_lib
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.engine import epoch, experiment
from acslwl_jax.engine.batching import seed_keys
from acslwl_jax.model import em
from acslwl_jax.model import tables as tables_lib

T_MAX = 20
SMALL = {"experiment.n_seeds": 32, "experiment.t_max": T_MAX, "experiment.max_epochs": 2, "em.max_iters": 5,
         "output.trace_seeds": 2}


def _run(**overrides):
    cfg = load_config(overrides={**SMALL, **overrides})
    static, phase_params, spec = params_lib.phase2_inputs(cfg)
    result = experiment.run_phase2(static, phase_params, spec, prior=params_lib.paper_prior(cfg))
    return result, (cfg, static, phase_params)


@pytest.fixture(scope="module")
def runs():
    return {k: _run(**{"em.refit_every": k}) for k in (0, T_MAX, 7)}


def test_refit_every_t_max_equals_refit_every_0(runs):
    """One segment of t_max steps has no refit inside the epoch: the same numbers as once per epoch."""
    a, b = runs[0][0], runs[T_MAX][0]
    for name in a.summary._fields:
        np.testing.assert_array_equal(getattr(a.summary, name), getattr(b.summary, name), err_msg=name)
    for name in a.traces._fields:
        np.testing.assert_array_equal(getattr(a.traces, name), getattr(b.traces, name), err_msg=name)


def test_an_epoch_without_the_hidden_variable_is_not_refitted(runs):
    """Epoch 0 (no HV yet) in segments of 7 steps walks the world with the unsegmented step keys:
    the same trajectories, detections and surprises as once per epoch."""
    a, c = runs[0][0], runs[7][0]
    assert not np.asarray(a.summary.hv_active)[:, 0].any()
    for name in ("steps", "bumps", "reached", "n_latent", "related", "n_reject", "fence_steps", "n_impossible"):
        np.testing.assert_array_equal(np.asarray(getattr(a.summary, name))[:, 0],
                                      np.asarray(getattr(c.summary, name))[:, 0], err_msg=name)
    for name in ("x", "x_next", "action", "pos", "pos_next", "bumped", "active", "latent"):
        np.testing.assert_array_equal(np.asarray(getattr(a.traces, name))[:, 0],
                                      np.asarray(getattr(c.traces, name))[:, 0], err_msg=name)
    np.testing.assert_allclose(np.asarray(a.traces.c_u)[:, 0], np.asarray(c.traces.c_u)[:, 0], rtol=1e-6)
    # ... and with the HV on (epoch 1) the refits change what the agent does
    assert np.asarray(a.summary.hv_active)[:, 1].all()
    assert not np.array_equal(np.asarray(a.traces.action)[:, 1], np.asarray(c.traces.action)[:, 1])


def test_refit_every_k_acts_with_the_model_fitted_on_the_steps_so_far(runs):
    """Seed 0, epoch 1 (played with the HV), K = 7: steps 0-6 follow the policy the epoch started
    with; steps 7-13 follow the policy of EM from the prior on the cumulative data so far (epoch 0
    and steps 0-6 of epoch 1), fitted independently here; their surprises are scored against it."""
    res, (cfg, static, phase_params) = runs[7]
    prior = params_lib.paper_prior(cfg)
    key = seed_keys(cfg.experiment.seed, 0, 1)[0]
    step = jax.jit(functools.partial(epoch.epoch_step, static=static))
    carry = epoch.init_carry(prior, static, phase_params.rollout)
    carry, row, _ = step(carry, key, jnp.int32(0), phase_params, prior=prior)
    assert bool(carry.hv_on), "seed 0 must add the HV in epoch 0 for this test"
    carry1 = carry
    _, _, trace = step(carry1, key, jnp.int32(1), phase_params, prior=prior)
    # the batched run gives seed 0 the same epoch
    np.testing.assert_array_equal(np.asarray(trace.action), np.asarray(res.traces.action)[0, 1])
    np.testing.assert_array_equal(np.asarray(trace.x), np.asarray(res.traces.x)[0, 1])

    k = 7
    x, action = np.asarray(trace.x), np.asarray(trace.action)
    active = np.asarray(trace.active)
    idx = np.asarray(jax.vmap(tables_lib.state_index)(jnp.asarray(x)))
    start_actions = np.asarray(carry1.agent.actions)
    assert np.array_equal(action[:k][active[:k]], start_actions[idx[:k]][active[:k]])

    # the refit after segment 0, computed here from its definition
    _, key_em = jax.random.split(jax.random.fold_in(key, 1))
    played = epoch.trace_transitions(trace)
    played = played._replace(valid=played.valid & (jnp.arange(T_MAX) < k))
    data = epoch.epoch_data(carry1.data, played, jnp.int32(1), static)
    pend = epoch.Pending(jax.random.fold_in(key_em, 1), jnp.array(True), jnp.array(False), jnp.array(True),
                         carry1.related, jnp.array(True), played, em.visit_counts(played, carry1.model.hv.dtype))
    fit = jax.jit(functools.partial(epoch.fit_epoch, static=static))(carry1, pend, data, prior, phase_params,
                                                                     epoch=jnp.int32(1))
    refit_actions = np.asarray(fit.agent.actions)
    seg = slice(k, 2 * k)
    sel = active[seg]
    assert sel.any(), "seed 0 must still be walking in segment 1"
    np.testing.assert_array_equal(action[seg][sel], refit_actions[idx[seg]][sel])
    # the test is not vacuous: the refit changed the decision of a state visited in segment 1
    assert np.any(refit_actions[idx[seg]][sel] != start_actions[idx[seg]][sel])
    # segment 1's steps are scored against the refitted model (its MEU of x_t)
    np.testing.assert_array_equal(np.asarray(trace.meu)[seg][sel], np.asarray(fit.agent.meus)[idx[seg]][sel])


def test_refit_every_is_validated():
    for bad in (-1, 100_001):
        with pytest.raises(ConfigError, match=r"em\.refit_every"):
            load_config(overrides={"em.refit_every": bad})
    assert load_config().em.refit_every == 0
