"""Seed-range shards (``experiment.seed_start``): per-seed rows of the shards equal the one run's;
the aggregation and :func:`merge_shards` merge them into one table and one summary."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from acslwl_jax import params
from acslwl_jax.config import ConfigError, load_config
from acslwl_jax.engine import experiment
from acslwl_jax.output import aggregate, tables

# chunk_size 32 everywhere: one compiled shape for every run of this module (results do not depend on
# the chunk size: tests/test_experiment.py, tests/test_sharding.py).
TINY = {"experiment.t_max": 15, "experiment.max_epochs": 2, "em.max_iters": 3, "output.trace_seeds": 2,
        "experiment.chunk_size": 32}


def _cfg(**over):
    return load_config(overrides={**TINY, **over})


def _phase2(cfg):
    return experiment.run_phase2(*params.phase2_inputs(cfg), prior=params.paper_prior(cfg))


@pytest.fixture(scope="module")
def single():
    batch = _phase2(_cfg(**{"experiment.n_seeds": 80}))
    return tables.seeds_table(batch), batch


def test_shards_equal_the_single_run(single):
    seeds, batch = single
    # 24 and 40 are not multiples of the 32-seed blocks: the shard aligns its blocks internally.
    parts = [(0, 24), (24, 16), (40, 40)]  # (seed_start, n_seeds)
    rows, finals = [], []
    for start, n in parts:
        b = _phase2(_cfg(**{"experiment.n_seeds": n, "experiment.seed_start": start}))
        t = tables.seeds_table(b)
        assert t.seed.min() == start and t.seed.max() == start + n - 1
        rows.append(t)
        finals.append(b.final)
    merged = pd.concat(rows, ignore_index=True)
    pd.testing.assert_frame_equal(merged, seeds, check_exact=True)
    for name in ("hv", "cpts"):
        one = getattr(batch.final.model, name)
        got = [getattr(f.model, name) for f in finals]
        if name == "cpts":
            for k in range(4):
                np.testing.assert_array_equal(np.concatenate([g[k] for g in got]), one[k])
        else:
            np.testing.assert_array_equal(np.concatenate(got), one)


def test_a_shard_traces_its_own_first_seeds():
    shard = _phase2(_cfg(**{"experiment.n_seeds": 8, "experiment.seed_start": 37}))
    one = _phase2(_cfg(**{"experiment.n_seeds": 39, "output.trace_seeds": 39}))
    steps = tables.steps_table(shard)
    assert sorted(steps.seed.unique()) == [37, 38]
    ref = tables.steps_table(one)
    pd.testing.assert_frame_equal(steps, ref[ref.seed >= 37].reset_index(drop=True), check_exact=True)


def test_seed_start_range_is_validated():
    with pytest.raises(ConfigError, match="experiment.seed_start"):
        _cfg(**{"experiment.seed_start": -1})
    with pytest.raises(ConfigError, match="experiment.seed_start"):
        _cfg(**{"experiment.seed_start": 2**31 - 10, "experiment.n_seeds": 11})


def _cli(args, cwd):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(pathlib.Path(__file__).resolve().parents[1])
    env.setdefault("JAX_COMPILATION_CACHE_DIR",
                   env.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests")))
    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc


def test_sharded_sweep_merges_to_the_single_run(tmp_path):
    tiny = ["experiment.t_max=15", "experiment.max_epochs=2", "em.max_iters=3", "output.progress=false"]
    _cli(["experiment.n_seeds=48", f"output.dir={tmp_path / 'one'}", *tiny], tmp_path)
    _cli(["-m", "+sweep=shards", "experiment.n_seeds=16", "experiment.seed_start=0,16,32",
          f"hydra.sweep.dir={tmp_path / 'sweep'}", *tiny], tmp_path)
    shard_dirs = sorted(p.parent for p in (tmp_path / "sweep").glob("*/DONE"))
    assert len(shard_dirs) == 3
    # The sweep's own aggregate.parquet (the callback) holds one group over all 48 seeds.
    agg = pd.read_parquet(tmp_path / "sweep" / "aggregate.parquet")
    assert len(agg) == 2 and (agg.n_shards == 3).all() and (agg.n_seeds == 48).all()
    assert "experiment.seed_start" not in agg.columns
    one = aggregate.aggregate_directory(tmp_path / "one", out=tmp_path / "one.parquet", figures=False)
    cols = [c for c in one.columns if c.startswith(("k_", "rate_", "bumps_", "steps_", "right_share_"))
            or c in ("epoch", "n", "n_active", "n_hv_active")]
    pd.testing.assert_frame_equal(agg[cols], one[cols], check_exact=True)
    seeds, summary = aggregate.merge_shards(reversed(shard_dirs))
    pd.testing.assert_frame_equal(seeds, pd.read_parquet(tmp_path / "one" / "seeds.parquet"), check_exact=True)
    expected = json.loads((tmp_path / "one" / "summary.json").read_text())
    assert json.loads(json.dumps(summary)) == expected
    with pytest.raises(aggregate.AggregateError, match="overlapping"):
        aggregate.merge_shards([shard_dirs[0], shard_dirs[0]])
