"""A real SLURM cluster: a tiny sweep through ``hydra/launcher=slurm`` (sbatch via submitit).

The cluster is a single node on this machine, started by ``scripts/slurm_cluster.sh`` (which
``.ci/run`` calls before pytest; the test calls it again, which is a no-op when the node is up).
The test skips only where the script cannot install Slurm (exit status 3: not root, no apt, no
package); a cluster that is installed but does not come up is a failure.
"""

import os
import pathlib
import subprocess
import sys

import pandas as pd
import pytest

from acslwl_jax import params
from acslwl_jax.config import load_config
from acslwl_jax.engine import experiment
from acslwl_jax.output import aggregate, tables

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "slurm_cluster.sh"
SLURM = ["hydra/launcher=slurm", "hydra.launcher.partition=debug", "hydra.launcher.gpus_per_node=0",
         "hydra.launcher.cpus_per_task=1", "hydra.launcher.mem_gb=2", "hydra.launcher.timeout_min=10"]


@pytest.fixture(scope="module")
def cluster():
    proc = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, timeout=900)
    if proc.returncode == 3:
        pytest.skip(f"Slurm cannot be installed here (scripts/slurm_cluster.sh exit 3): {proc.stderr.strip()}")
    assert proc.returncode == 0, f"the SLURM cluster did not come up:\n{proc.stdout}\n{proc.stderr}"
    return proc.stderr


def _env():
    env = dict(os.environ)
    # The jobs run python in this environment (sbatch exports it): they import this tree.
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cache = env.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def _run(args, cwd):
    return subprocess.run([sys.executable, "-m", "acslwl_jax.cli", "-m", *args], cwd=cwd, env=_env(),
                          capture_output=True, text=True, timeout=600)


def test_tiny_sweep_runs_through_sbatch_and_aggregates(cluster, tmp_path):
    sweep = tmp_path / "sweep"
    proc = _run(["+sweep=[alpha,tiny]", "surprise.alpha=0.01,0.2", "surprise.test=per_step",
                 "surprise.detect_threshold=null", f"hydra.sweep.dir={sweep}", *SLURM], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    jobs = sorted(p.parent for p in sweep.glob("*/DONE"))
    assert len(jobs) == 2
    # Every job ran as a SLURM array task: submitit's per-task log folders carry the job id.
    logs = sorted((sweep / ".submitit").glob("*_*/*_log.out"))
    assert len(logs) == 2, sorted(p.name for p in (sweep / ".submitit").iterdir())
    for log in logs:
        job_id = log.parent.name.split("_")[0]
        assert job_id.isdigit()
    agg = pd.read_parquet(sweep / "aggregate.parquet")
    assert len(agg) == 2 * 2  # 2 jobs x max_epochs=2 (tiny)
    assert sorted(agg["surprise.alpha"].unique()) == [0.01, 0.2]
    assert (agg.n == 4).all() and (agg.n_seeds == 4).all()
    for job in jobs:
        seeds = pd.read_parquet(job / "seeds.parquet")
        for epoch, row in agg[agg.job == job.name].set_index("epoch").iterrows():
            g = seeds[seeds.epoch == epoch]
            assert row.k_detected == int(g.detected.sum())
            assert row.bumps_mean == pytest.approx(g.bumps.mean())


def test_sharded_experiment_through_sbatch_merges_to_one_run(cluster, tmp_path):
    tiny = {"experiment.t_max": 15, "experiment.max_epochs": 2, "em.max_iters": 3}
    sweep = tmp_path / "shards"
    proc = _run(["+sweep=shards", "experiment.n_seeds=16", "experiment.seed_start=0,16",
                 "output.progress=false", *(f"{k}={v}" for k, v in tiny.items()),
                 f"hydra.sweep.dir={sweep}", *SLURM], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    shard_dirs = sorted(p.parent for p in sweep.glob("*/DONE"))
    assert len(shard_dirs) == 2
    assert len(list((sweep / ".submitit").glob("*_*/*_log.out"))) == 2
    agg = pd.read_parquet(sweep / "aggregate.parquet")
    assert (agg.n_shards == 2).all() and (agg.n == 32).all()
    merged, summary = aggregate.merge_shards(shard_dirs)
    cfg = load_config(overrides={**tiny, "experiment.n_seeds": 32})
    one = tables.seeds_table(experiment.run_phase2(*params.phase2_inputs(cfg), prior=params.paper_prior(cfg)))
    pd.testing.assert_frame_equal(merged, one, check_exact=True)
    assert summary["n_seeds"] == 32
