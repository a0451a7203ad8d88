"""The CLI end to end on a tiny configuration: the files and their documented columns."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from acslwl_jax.output.tables import SEED_COLUMNS, STEP_COLUMNS

TINY = ["experiment.n_seeds=6", "experiment.t_max=25", "experiment.max_epochs=2",
        "output.trace_seeds=2", "em.max_iters=5", "output.progress=false"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "job"
    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *TINY, f"output.dir={out}"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_writes_the_documented_files(run_dir):
    out, proc = run_dir
    for name in ("seeds.parquet", "steps.parquet", "run.json", "summary.json", "cpts.npz", "DONE"):
        assert (out / name).is_file(), name
    seeds = pd.read_parquet(out / "seeds.parquet")
    assert list(seeds.columns) == list(SEED_COLUMNS)
    assert len(seeds) == 6 * 2
    steps = pd.read_parquet(out / "steps.parquet")
    assert list(steps.columns) == list(STEP_COLUMNS)
    assert len(steps) == 2 * 2 * 25
    assert not seeds.select_dtypes("number").isna().any().any()
    run = json.loads((out / "run.json").read_text())
    assert run["config"]["experiment"]["n_seeds"] == 6
    assert "jax" in run["versions"] and run["wall_time_s"] > 0
    assert "experiment.n_seeds=6" in run["overrides"]
    cpts = np.load(out / "cpts.npz")
    assert cpts["hv"].shape == (6, 5, 11, 2, 2)
    assert "detection in epoch 0" in proc.stdout


def test_rerun_skips_finished_job(run_dir):
    out, _ = run_dir
    before = (out / "seeds.parquet").stat().st_mtime_ns
    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *TINY, f"output.dir={out}"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0
    assert "skipped" in proc.stdout
    assert (out / "seeds.parquet").stat().st_mtime_ns == before


def test_refuses_to_overwrite_without_resume(run_dir):
    out, _ = run_dir
    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *TINY, f"output.dir={out}",
                           "output.resume=false"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2
    assert "refusing to overwrite" in proc.stderr


def test_learned_initial_ddn_runs_phase1_then_phase2(tmp_path):
    """agent.initial_ddn=learned: phase 1 (causal discovery) then phase 2, end to end."""
    out = tmp_path / "learned"
    proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *TINY, f"output.dir={out}",
                           "agent.initial_ddn=learned", "phase1.steps=2000"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    edges = pd.read_parquet(out / "phase1_edges.parquet")
    assert {"seed", "kind", "source", "target", "score"} <= set(edges.columns)
    assert set(edges.seed) == set(range(6))
    report = json.loads((out / "phase1.json").read_text())
    assert report["n_seeds"] == 6
    run = json.loads((out / "run.json").read_text())
    assert "phase1" in run and run["phase1_wall_s"] > 0
    cpts = np.load(out / "cpts.npz")
    np.testing.assert_allclose(cpts["cpt_D"].sum(axis=1), 1.0, atol=1e-5)
