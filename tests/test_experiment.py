"""Phase 2 over seeds: end to end on the default config, chunk-size independence, stopping."""

import dataclasses

import numpy as np
import pandas as pd
import pytest

from acslwl_jax import params
from acslwl_jax.config import load_config
from acslwl_jax.engine import batching, epoch, experiment
from acslwl_jax.output import tables


def run_phase2(cfg):
    """Phase 2 of a configuration with the paper prior (what acslwl_jax.api does for initial_ddn=paper)."""
    return experiment.run_phase2(*params.phase2_inputs(cfg), prior=params.paper_prior(cfg))


@pytest.fixture(scope="module")
def default64():
    """The default configuration with 64 seeds (SPEC defaults otherwise)."""
    cfg = load_config(overrides={"experiment.n_seeds": 64, "output.trace_seeds": 4})
    return cfg, run_phase2(cfg)


def test_end_to_end_default_config(default64):
    cfg, batch = default64
    seeds = tables.seeds_table(batch)
    assert list(seeds.columns) == list(tables.SEED_COLUMNS)
    assert len(seeds) == 64 * cfg.experiment.max_epochs
    assert seeds.detected.any(), "at least one of 64 seeds detects a latent variable"
    assert not seeds.select_dtypes("number").isna().any().any()
    assert np.isfinite(seeds.select_dtypes("number").to_numpy(float)).all()
    steps = tables.steps_table(batch)
    assert list(steps.columns) == list(tables.STEP_COLUMNS)
    assert len(steps) == 4 * cfg.experiment.max_epochs * cfg.experiment.t_max
    final = batch.final
    structure = np.asarray(final.related) & np.asarray(final.hv_on)[:, None]
    summary = tables.summarise_run(seeds, np.asarray(final.model.hv), np.asarray(final.model.cpts[2]), structure)
    for key in ("detection_rate_epoch0", "hv_added_rate", "structure_sets", "hv_table_bt_d", "before",
                "with_hv_all_epochs", "per_epoch"):
        assert key in summary
    r = summary["detection_rate_epoch0"]
    assert r["lo"] <= r["rate"] <= r["hi"]
    assert sorted(summary["per_epoch"]) == list(range(cfg.experiment.max_epochs))
    assert summary["per_epoch"][0]["bumps"]["mean"] == summary["before"]["bumps"]["mean"]


def test_learned_cpts_are_column_stochastic(default64):
    _, batch = default64
    for cpt in batch.final.model.cpts:
        np.testing.assert_allclose(np.asarray(cpt).sum(axis=1), 1.0, atol=1e-5)
    hv = np.asarray(batch.final.model.hv)
    assert ((hv >= 0) & (hv <= 1)).all()
    # Seeds without the HV keep P(HV=1) = 0 everywhere.
    off = ~np.asarray(batch.final.hv_on)
    assert np.all(hv[off] == 0)


def test_hv_is_added_at_the_first_epoch_with_related_variables(default64):
    _, batch = default64
    s = batch.summary
    related_any = np.asarray(s.related).any(-1) & np.asarray(s.epoch_active)
    added = np.asarray(s.hv_added)
    for i in range(added.shape[0]):
        if related_any[i].any():
            first = int(np.argmax(related_any[i]))
            assert added[i, first] and added[i].sum() == 1
            assert int(batch.final.detect_epoch[i]) == first
        else:
            assert not added[i].any() and int(batch.final.detect_epoch[i]) == -1


def test_stopped_seeds_no_longer_change(default64):
    _, batch = default64
    s = batch.summary
    stopped, change, active = (np.asarray(s.stopped), np.asarray(s.cpt_change), np.asarray(s.epoch_active))
    for i in range(stopped.shape[0]):
        for e in range(1, stopped.shape[1]):
            if stopped[i, e - 1]:
                assert not active[i, e] and change[i, e] == 0.0


def test_chunk_size_does_not_change_results():
    base = load_config(overrides={"experiment.n_seeds": 10, "experiment.t_max": 30,
                                  "experiment.max_epochs": 2, "em.max_iters": 10, "output.trace_seeds": 3})
    full = tables.seeds_table(run_phase2(base))
    chunked_cfg = dataclasses.replace(base, experiment=dataclasses.replace(base.experiment, chunk_size=4))
    chunked = tables.seeds_table(run_phase2(chunked_cfg))
    pd.testing.assert_frame_equal(full, chunked)


def test_repeated_runs_reuse_the_jitted_epoch():
    """A second run_phase2 of the same static configuration takes the memoised jitted epoch (no
    new trace or compile); another static configuration gets its own."""
    cfg = load_config(overrides={"experiment.n_seeds": 32, "experiment.t_max": 10, "experiment.max_epochs": 2,
                                 "output.trace_seeds": 0})
    static = params.phase2_static(cfg)
    fn = batching.make_batched_epoch(static, with_trace=False)
    hits = batching.cached_batched_epoch.cache_info().hits
    assert batching.make_batched_epoch(static, with_trace=False) is fn
    assert batching.cached_batched_epoch.cache_info().hits == hits + 1
    assert batching.make_batched_epoch(dataclasses.replace(static, t_max=11), with_trace=False) is not fn
    first = run_phase2(cfg)
    traces = fn._cache_size()
    second = run_phase2(cfg)
    assert fn._cache_size() == traces == 1, "the second run compiled its epoch again"
    np.testing.assert_array_equal(first.summary.em_loglik, second.summary.em_loglik)


def test_model_world_kind_runs_through_the_same_loop():
    """env.kind=model_world swaps the rollout for the known-DDN world; the rest is the same loop."""
    cfg = load_config(overrides={"experiment.n_seeds": 8, "experiment.t_max": 30, "experiment.max_epochs": 2,
                                 "env.kind": "model_world", "world.effect": 1.0, "em.max_iters": 10,
                                 "output.trace_seeds": 2})
    batch = run_phase2(cfg)
    seeds = tables.seeds_table(batch)
    assert (seeds.bumps == 0).all()  # no fence in the model world
    assert np.isfinite(seeds.select_dtypes("number").to_numpy(float)).all()
    assert np.allclose(np.asarray(batch.traces.pos), 0.0)
    assert seeds.detected.any()


@pytest.mark.parametrize("per_seed", [False, True])
def test_batched_epoch_runs_em_only_where_needed_and_equals_the_per_seed_epoch(per_seed):
    """make_batched_epoch (EM for the fitting seeds only, gathered into blocks: batching.compacted)
    gives every seed the bits of the per-seed definition epoch_step (EM computed for all, selected by
    run_em), over epochs where some seeds fit and others have stopped; the prior shared or per seed."""
    import jax
    import jax.numpy as jnp

    # visited_tv with a loose tolerance: part of the seeds converge within 4 epochs, so the comparison
    # covers epochs where some seeds fit and others do not (under the default stable rule none would)
    cfg = load_config(overrides={"experiment.n_seeds": 96, "experiment.t_max": 30, "experiment.max_epochs": 4,
                                 "em.max_iters": 10, "experiment.epoch_tol": 0.3, "experiment.stop": "visited_tv"})
    static, phase, _ = params.phase2_inputs(cfg)
    prior = params.paper_prior(cfg)
    n = 96
    keys = batching.seed_keys(cfg.experiment.seed, 0, n)
    if per_seed:  # a different prior per seed: the paper prior with each seed's own p
        from acslwl_jax.model import ddn

        priors = [ddn.paper_prior(float(p)) for p in np.linspace(0.1, 0.3, n)]
        prior_arg = jax.tree.map(lambda *a: jnp.stack(a), *priors)
        init = jax.jit(jax.vmap(lambda q: epoch.init_carry(q, static, phase.rollout)))
        carry_a, carry_b = init(prior_arg), init(prior_arg)
    else:
        prior_arg = prior
        init = jax.jit(jax.vmap(lambda _: epoch.init_carry(prior, static, phase.rollout)))
        carry_a, carry_b = init(jnp.arange(n)), init(jnp.arange(n))
    batched = batching.make_batched_epoch(static, prior_per_seed=per_seed)
    step = batching.blocked(lambda c, k, q, e, p: epoch.epoch_step(c, k, e, p, static, q))
    if per_seed:
        reference = jax.jit(lambda c, k, e, p, q: step((c, k, q), e, p))
    else:
        one = batching.blocked(lambda c, k, e, p, q: epoch.epoch_step(c, k, e, p, static, q))
        reference = jax.jit(lambda c, k, e, p, q: one((c, k), e, p, q))
    fitting, reordered = [], False
    for e in range(static.max_epochs):
        e_now = jnp.asarray(e, jnp.int32)
        last_iterations = np.asarray(carry_a.em_iterations)  # the EM blocks' order (carry_a is donated)
        carry_a, sum_a, trace_a = batched(carry_a, keys, e_now, phase, prior_arg)
        carry_b, sum_b, trace_b = reference(carry_b, keys, e_now, phase, prior_arg)
        ran = np.asarray(sum_a.em_ran)
        np.testing.assert_array_equal(np.asarray(carry_a.em_iterations),
                                      np.where(ran, np.asarray(sum_a.em_iterations), last_iterations))
        reordered |= not np.array_equal(batching.block_order(ran, last_iterations), batching.block_order(ran))
        for name, a, b in zip(sum_a._fields, sum_a, sum_b, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"epoch {e} {name}")
        for a, b in zip(jax.tree.leaves(carry_a), jax.tree.leaves(carry_b), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"epoch {e} carry")
        np.testing.assert_array_equal(np.asarray(trace_a.c_u), np.asarray(trace_b.c_u))
        fitting.append(float(np.mean(sum_a.em_ran)))
    # the comparison covered epochs where only part of the seeds fit, and blocks that the last fits'
    # iteration counts reordered
    assert any(0 < f < 1 for f in fitting), fitting
    assert reordered


def test_block_order_puts_the_flagged_seeds_first_by_descending_priority():
    """batching.block_order: flagged seeds first (by descending priority, ties in seed order), the
    rest after them in seed order; without a priority, the flagged seeds in seed order."""
    flags = np.array([True, False, True, True, False, True, True])
    priority = np.array([2, 9, 5, 2, 7, 0, 5])
    np.testing.assert_array_equal(batching.block_order(flags, priority), [2, 6, 0, 3, 5, 1, 4])
    np.testing.assert_array_equal(batching.block_order(flags), [0, 2, 3, 5, 6, 1, 4])
    np.testing.assert_array_equal(batching.block_order(np.zeros(3, bool), np.array([3, 1, 2])), [0, 1, 2])


def test_seed_keys_are_the_root_key_folded_with_each_global_index():
    # seed_keys is one compiled function per chunk size; its keys must stay fold_in(PRNGKey(seed), i)
    # for the global seed index i (every recorded result depends on them), at any chunk start.
    import jax

    root = jax.random.PRNGKey(123)
    want = np.stack([np.asarray(jax.random.fold_in(root, i)) for i in range(40, 72)])
    np.testing.assert_array_equal(np.asarray(batching.seed_keys(123, 40, 72)), want)
    np.testing.assert_array_equal(np.asarray(batching.seed_keys(123, 0, 72))[40:], want)
