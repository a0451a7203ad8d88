"""Streaming outputs (output/stream.py): chunk-by-chunk files equal the in-memory tables, and the
peak memory of a run grows with the chunk size, not with the number of seeds."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from acslwl_jax import params
from acslwl_jax.config import load_config
from acslwl_jax.engine import experiment
from acslwl_jax.output import stream, tables


def _phase2(cfg, **kw):
    static, phase_params, spec = params.phase2_inputs(cfg)
    return experiment.run_phase2(static, phase_params, spec, prior=params.paper_prior(cfg),
                                 control_params=params.control_params(cfg, phase_params), **kw)


TINY = {"experiment.t_max": 15, "experiment.max_epochs": 2, "em.max_iters": 3}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same 80 seeds (from seed 8) in memory and streamed in chunks of 32 (with the no-fence control),
    and what the writer held after each chunk."""
    over = {**TINY, "experiment.n_seeds": 80, "experiment.seed_start": 8, "output.trace_seeds": 40}
    one = _phase2(load_config(overrides=over))
    out = tmp_path_factory.mktemp("stream")
    writer = stream.StreamWriter(out)
    kept = []  # (seeds added so far, what the writer holds after each chunk)

    def sink(chunk):
        writer.add(chunk)
        kept.append((writer.n_seeds, _held(writer)))

    timing = _phase2(load_config(overrides={**over, "experiment.chunk_size": 32}), sink=sink)
    summary = writer.close()
    return one, out, summary, timing, kept


def _held(obj) -> dict:
    """What an object's attributes hold: ``{"frames": rows in DataFrames, "bytes": array bytes}``."""
    held = {"frames": 0, "bytes": 0}

    def walk(v):
        if isinstance(v, pd.DataFrame | pd.Series):
            held["frames"] += len(v)
            held["bytes"] += int(v.memory_usage(deep=True).sum() if isinstance(v, pd.DataFrame)
                                 else v.memory_usage(deep=True))
        elif isinstance(v, np.ndarray):
            held["bytes"] += v.nbytes
        elif isinstance(v, list | tuple):
            for x in v:
                walk(x)
        elif isinstance(v, dict):
            for x in v.values():
                walk(x)

    for v in vars(obj).values():
        walk(v)
    return held


def test_streamed_tables_equal_the_in_memory_tables(runs):
    one, out, _, timing, _ = runs
    assert timing.summary is None and timing.timings.n_chunks == 3
    pd.testing.assert_frame_equal(pd.read_parquet(out / "seeds.parquet"), tables.seeds_table(one),
                                  check_exact=True)
    # 40 traced seeds span the first two chunks.
    pd.testing.assert_frame_equal(pd.read_parquet(out / "steps.parquet"), tables.steps_table(one),
                                  check_exact=True)
    import pyarrow.parquet as pq

    assert pq.ParquetFile(out / "seeds.parquet").num_row_groups == 3  # one row group per chunk


def test_streamed_cpts_and_summary_equal_the_in_memory_ones(runs):
    one, out, summary, _, _ = runs
    shards = sorted((out / stream.CPT_DIR).glob("part-*.npz"))
    assert len(shards) == 3
    got = stream.read_cpts(out)
    want = stream.cpt_arrays(one)
    assert set(got) == set(stream.CPT_KEYS)
    for k in stream.CPT_KEYS:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert got["seed"][0] == 8 and got["seed"][-1] == 87
    sub = stream.read_cpts(out, keys=["hv"], seeds=[9, 70])
    np.testing.assert_array_equal(sub["seed"], [9, 70])
    np.testing.assert_array_equal(sub["hv"], want["hv"][[1, 62]])
    seeds = tables.seeds_table(one)
    full = tables.summarise_run(seeds, want["hv"], want["cpt_BT"], want["structure"], want["hv_visits"],
                                tables.control_table(one))
    assert summary["claims"] == full["claims"] and "control_no_fence" in summary
    pd.testing.assert_frame_equal(pd.read_parquet(out / "control.parquet"), tables.control_table(one),
                                  check_exact=True)
    assert json.dumps(summary, sort_keys=True) == json.dumps(full, sort_keys=True)
    assert json.loads(json.dumps(summary)) == json.loads(json.dumps(full))


def test_the_writer_keeps_no_rows_and_a_few_bytes_per_seed(runs):
    # The summary's table columns are read back from the files at close, not kept per chunk: what
    # the writer holds is the per-seed CPT slices (summary_arrays, visits_input), ~148 B a seed.
    kept = runs[4]
    assert len(kept) == 3 and kept[-1][0] == 80  # three chunks
    for n, held in kept:
        assert held["frames"] == 0, (n, held)
        assert held["bytes"] <= 200 * n, (n, held)


def test_summary_columns_read_back_equal_the_table(runs):
    one, out, _, _, _ = runs
    want = tables.seeds_table(one)[list(stream.SUMMARY_COLUMNS)]
    control = tables.control_table(one)[list(stream.SUMMARY_COLUMNS)]
    for rows in (1, 64, 10**9):  # one row group, two, all three at a time
        got = stream.read_summary_columns(out / "seeds.parquet", batch_rows=rows)
        assert isinstance(got.related_set.dtype, pd.CategoricalDtype)
        pd.testing.assert_frame_equal(got.astype({"related_set": str}), want, check_exact=True)
    got = stream.read_summary_columns(out / "control.parquet")
    pd.testing.assert_frame_equal(got.astype({"related_set": str}), control, check_exact=True)


def test_the_summary_reads_the_file_a_column_at_a_time(runs):
    # StreamWriter.close gives summarise_run a ParquetColumns: it holds at most `keep` columns of the
    # table at once and reads each column a few times, not once per row subset.
    one, out, summary, _, _ = runs
    want = stream.cpt_arrays(one)
    seeds, control = stream.ParquetColumns(out / "seeds.parquet"), stream.ParquetColumns(out / "control.parquet")
    assert len(seeds) == 80 * 2 and "bumps" in seeds and "x" not in seeds
    pd.testing.assert_series_equal(seeds.bumps, tables.seeds_table(one)["bumps"], check_exact=True)
    got = tables.summarise_run(seeds, want["hv"], want["cpt_BT"], want["structure"], want["hv_visits"], control)
    assert json.dumps(got, sort_keys=True) == json.dumps(summary, sort_keys=True)
    n_columns = len(stream.SUMMARY_COLUMNS)
    assert n_columns < seeds.reads <= 2 * n_columns, seeds.reads
    assert len(seeds._cache) <= 4
    with pytest.raises(KeyError):
        seeds["x"]
    with pytest.raises(ValueError, match="no column"):
        stream.ParquetColumns(out / "seeds.parquet", columns=["bumps", "nope"])


_RSS_SCRIPT = r"""
import json, sys, tempfile
import acslwl_jax
from acslwl_jax import params
from acslwl_jax.config import load_config
from acslwl_jax.engine import experiment
from acslwl_jax.output import stream

def rss(field):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) / 1024
n, chunk = int(sys.argv[1]), int(sys.argv[2])
cfg = load_config(overrides={"experiment.n_seeds": n, "experiment.chunk_size": chunk,
                             "experiment.t_max": 10, "experiment.max_epochs": 2, "em.max_iters": 3,
                             "output.trace_seeds": 1})
import jax.numpy as jnp
jnp.zeros(1).block_until_ready()
base = rss("VmRSS")
with tempfile.TemporaryDirectory() as d:
    w = stream.StreamWriter(d)
    experiment.run_phase2(*params.phase2_inputs(cfg), prior=params.paper_prior(cfg), sink=w.add)
    w.close()
print(json.dumps({"base": base, "peak": rss("VmHWM")}))
"""


@pytest.mark.skipif(not pathlib.Path("/proc/self/status").exists(), reason="needs /proc (Linux)")
def test_peak_memory_of_8_chunks_is_not_8_times_one_chunk():
    chunk = 1024  # a chunk's carry (model + prior per seed) is ~140 MB: visible above the runtime
    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(__file__).resolve().parents[1]))

    def measure(n):
        proc = subprocess.run([sys.executable, "-c", _RSS_SCRIPT, str(n), str(chunk)], env=env,
                              capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return json.loads(proc.stdout.strip().splitlines()[-1])

    one, eight = measure(chunk), measure(8 * chunk)
    grow1, grow8 = one["peak"] - one["base"], eight["peak"] - eight["base"]
    assert grow1 > 50, one  # the chunk itself is measurable
    # Kept in memory, 8 chunks would need ~8x one chunk's growth; streamed, about the same.
    assert grow8 < 1.5 * grow1, (one, eight)


def test_acslwl_run_streams_when_chunked(runs, tmp_path):
    one, _, summary, _, _ = runs
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(__file__).resolve().parents[1]))
    over = [f"{k}={v}" for k, v in TINY.items()] + [
        "experiment.n_seeds=80", "experiment.seed_start=8", "output.trace_seeds=40",
        "experiment.chunk_size=32", "output.progress=false", f"output.dir={out}"]
    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *over], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert (out / "DONE").is_file() and not (out / "cpts.npz").exists()
    assert len(list((out / stream.CPT_DIR).glob("part-*.npz"))) == 3
    pd.testing.assert_frame_equal(pd.read_parquet(out / "seeds.parquet"), tables.seeds_table(one),
                                  check_exact=True)
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    np.testing.assert_array_equal(stream.read_cpts(out, keys=["hv"])["hv"], np.asarray(one.final.model.hv))


def test_memory_preflight_counts_a_streamed_run_by_its_chunk():
    from acslwl_jax import preflight
    from acslwl_jax.config import ConfigError

    streamed = load_config(overrides={"experiment.n_seeds": 1_000_000, "experiment.chunk_size": 8192})
    preflight.check_memory(streamed, available=8 * 2**30)  # a million seeds fit in 8 GiB when streamed
    with pytest.raises(ConfigError, match="experiment.n_seeds"):
        preflight.check_memory(load_config(overrides={"experiment.n_seeds": 1_000_000}), available=8 * 2**30)
