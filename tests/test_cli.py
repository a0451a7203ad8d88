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


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_help_lists_the_config_groups_and_the_keys_with_their_meaning():
    proc = _cli("--help")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    for group in ("+variant=NAME", "+sweep=NAME", "+logger=NAME", "hydra/launcher=NAME"):
        assert group in out
    assert "mlflow" in out and "clip" in out and "tiny" in out  # the groups' options
    # every key of the schema, with its default and the comment of acslwl_jax/config.py
    assert "surprise.alpha = 0.05  level of the observation surprise test" in out
    from acslwl_jax.config import schema_keys

    missing = [k for k in schema_keys() if f"    {k} = " not in out]
    assert not missing, missing
    assert "acslwl-compare" in out


@pytest.mark.parametrize(("override", "suggestion"), [
    ("surprise.alpah=0.1", "did you mean surprise.alpha"),
    ("experment.n_seeds=3", "did you mean experiment.n_seeds"),
    ("+variant=clipp", "did you mean +variant=clip"),
    ("+varient=clip", "did you mean +variant=clip"),
])
def test_a_typo_gets_its_suggestion_and_exit_2(override, suggestion):
    proc = _cli(override)
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip()
    assert "\n" not in line and line.startswith("acslwl-run: error:")
    assert suggestion in line


def test_suggestions_leave_known_names_alone():
    from acslwl_jax.config import suggest

    for ok in ("surprise.alpha=0.1", "+variant=clip", "+sweep=[alpha,tiny]", "hydra.launcher.n_jobs=2",
               "+logger=mlflow", "hydra/launcher=joblib"):
        assert suggest(ok) is None, ok
    assert suggest("+logger=mlfow") == "+logger=mlflow"
