"""Studies, the sweep layout, the joblib launcher, resume and the aggregation callback, for real.

One tiny 2 x 2 multirun (``+sweep=[alpha,tiny]``, ``hydra/launcher=joblib`` with ``n_jobs=2``) is
shared by the tests of this module; the study files themselves are checked by composition only.
"""

import itertools
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys

import matplotlib.image as mpimg
import pandas as pd
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

import acslwl_jax
import acslwl_jax.cli  # noqa: F401  (registers the config schema)
from acslwl_jax.config import ConfigError, load_config

CONF = pathlib.Path(acslwl_jax.__file__).parent / "conf"
# Grid studies (the basic sweeper); the design-space search (acslwl-search, conf/search/) is tested in
# tests/test_search.py.
STUDIES = sorted(p.stem for p in (CONF / "sweep").glob("*.yaml") if p.stem != "tiny")
SWEEP = ["+sweep=[alpha,tiny]", "surprise.alpha=0.01,0.2", "surprise.test=per_step,pooled",
         "surprise.detect_threshold=null"]
JOBLIB = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
Z = 1.959963984540054


def _env():
    env = dict(os.environ)
    cache = env.get("ACSLWL_TEST_CACHE", str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", cache)
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    env.pop("HYDRA_FULL_ERROR", None)
    return env


def _acslwl_run(args, cwd, timeout=400):
    return subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *args], cwd=cwd, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def _compose(overrides, hydra=True):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("config", overrides=overrides, return_hydra_config=hydra)


def _job_cfg(cfg):
    """The job's part of a composed config (without the hydra node) as a plain dict."""
    data = OmegaConf.to_container(cfg, resolve=False)
    data.pop("hydra", None)
    return data


# ----------------------------------------------------------------------------------------------
# The study files (composition only)


def test_sweeps_link_points_at_the_packaged_group():
    link = pathlib.Path(__file__).resolve().parents[1] / "sweeps"
    assert link.is_symlink() and link.resolve() == (CONF / "sweep").resolve()
    assert {"alpha", "geometry", "em", "seeds_scaling"} <= set(STUDIES)


@pytest.mark.parametrize("study", STUDIES)
def test_study_sets_its_name_grid_and_documented_seeds(study):
    cfg = _compose([f"+sweep={study}"])
    assert cfg.experiment.name == study
    params = dict(cfg.hydra.sweeper.params)
    assert len(params) >= 1
    text = (CONF / "sweep" / f"{study}.yaml").read_text()
    assert text.startswith("# @package _global_")
    if "experiment.n_seeds" not in params:
        assert cfg.experiment.n_seeds == 1024 and "n_seeds: 1024" in text


def _grid(params):
    parser = OverridesParser.create()
    axes = []
    for key, spec in params.items():
        (ov,) = parser.parse_overrides([f"{key}={spec}"])
        values = list(ov.sweep_iterator()) if ov.is_sweep_override() else [ov.value()]
        axes.append([(key, v) for v in values])
    return [dict(c) for c in itertools.product(*axes)]


@pytest.mark.parametrize("study", STUDIES)
def test_every_grid_point_of_a_study_is_a_valid_config(study):
    cfg = _compose([f"+sweep={study}"])
    grid = _grid(dict(cfg.hydra.sweeper.params))
    assert len(grid) >= 4
    for point in grid:
        c = load_config(_job_cfg(cfg), overrides=point)  # ConfigError on an invalid combination
        if study == "geometry":
            env = c.env
            r = env.agent_side / 2
            assert env.barrier_start[0] == env.barrier_end[0], point  # vertical fence
            assert env.barrier_start[1] < env.start[1] - r, point  # it blocks the straight path
            assert env.barrier_start[1] - r > 0, point  # a gap below it lets the agent through
            assert env.agent_side > env.spike_gap, point  # no slipping between two spikes


def test_geometry_rules_would_catch_an_invalid_grid():
    cfg = _compose(["+sweep=geometry"])
    with pytest.raises(ConfigError, match="env.barrier_end"):
        load_config(_job_cfg(cfg), overrides={"env.barrier_start": [5.0, 1.5]})


def test_alpha_study_with_tiny_resolves():
    cfg = _compose(["+sweep=[alpha,tiny]"])
    assert cfg.experiment.name == "alpha"
    assert cfg.experiment.n_seeds == 4 and cfg.experiment.t_max == 15
    assert set(cfg.hydra.sweeper.params) == {"surprise.alpha", "surprise.detect_threshold",
                                             "surprise.test"}
    assert len(_grid(dict(cfg.hydra.sweeper.params))) == 18
    load_config(_job_cfg(cfg))
    proc = _acslwl_run(["+sweep=[alpha,tiny]", "--cfg", "job"], cwd=None, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "name: alpha" in proc.stdout and "n_seeds: 4" in proc.stdout


def test_slurm_preset_composes_with_the_plugin():
    # hydra-submitit-launcher is in the [dev] and [slurm] extras; tests/test_slurm.py runs the preset
    # on a real cluster.
    cfg = _compose(["hydra/launcher=slurm"])
    assert cfg.hydra.launcher._target_.endswith("SlurmLauncher")
    assert cfg.hydra.launcher.gpus_per_node == 1 and cfg.hydra.launcher.partition is None


def test_sweep_selection_is_not_part_of_job_directories():
    cfg = _compose(["+sweep=alpha"])
    assert "sweep" in cfg.hydra.job.config.override_dirname.exclude_keys


def test_sweep_whose_jobs_would_share_a_directory_is_refused(tmp_path):
    """experiment.seed is left out of the job directory names: sweeping it alone would put every
    job into one directory (the later ones skipped as finished), so the sweep does not start."""
    sweep_dir = tmp_path / "seeds"
    proc = _acslwl_run(["-m", "+sweep=tiny", "experiment.seed=0,1",
                        f"hydra.sweep.dir={sweep_dir}"], cwd=tmp_path, timeout=120)
    assert proc.returncode == 2
    assert "2 jobs of this sweep would share the directory" in proc.stderr
    assert not sweep_dir.exists()


# ----------------------------------------------------------------------------------------------
# A real tiny multirun with the joblib launcher


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweeps")
    sweep_dir = root / "alpha"
    proc = _acslwl_run(["-m", *SWEEP, *JOBLIB, f"hydra.sweep.dir={sweep_dir}"], cwd=root)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return sweep_dir, proc


def _jobs(sweep_dir):
    return sorted(p.parent for p in sweep_dir.glob("*/DONE"))


def test_multirun_layout(sweep):
    sweep_dir, _ = sweep
    jobs = _jobs(sweep_dir)
    names = {p.name for p in jobs}
    assert names == {f"surprise.alpha={a},surprise.detect_threshold=null,surprise.test={t}"
                     for a in ("0.01", "0.2") for t in ("per_step", "pooled")}
    for job in jobs:
        for f in ("seeds.parquet", "steps.parquet", "run.json", "summary.json", "cpts.npz"):
            assert (job / f).is_file(), (job, f)
        run = json.loads((job / "run.json").read_text())
        assert run["config"]["experiment"]["name"] == "alpha"
        assert run["config"]["experiment"]["n_seeds"] == 4
        assert "+sweep=[alpha,tiny]" in run["overrides"]
    multirun = (sweep_dir / "multirun.yaml").read_text()
    assert "JoblibLauncher" in multirun and "n_jobs: 2" in multirun


def _wilson(k, n):
    p = k / n
    d = 1 + Z**2 / n
    c = (p + Z**2 / (2 * n)) / d
    h = Z * math.sqrt(p * (1 - p) / n + Z**2 / (4 * n**2)) / d
    return max(0.0, c - h), min(1.0, c + h)


def _check_table(df, sweep_dir, n_jobs=4):
    assert len(df) == n_jobs * 2 and df.job.nunique() == n_jobs
    assert set(df.columns) >= {"surprise.alpha", "surprise.test", "surprise.detect_threshold"}
    assert (df.study == "alpha").all() and (df.n_seeds == 4).all()
    assert sorted(df["surprise.alpha"].unique()) == [0.01, 0.2]
    assert sorted(df["surprise.test"].unique()) == ["per_step", "pooled"]
    assert df["surprise.detect_threshold"].isna().all()
    for _, row in df.iterrows():
        seeds = pd.read_parquet(sweep_dir / row.job / "seeds.parquet")
        g = seeds[seeds.epoch == row.epoch]
        for name in ("detected", "hv_added", "reached"):
            k, n = int(g[name].sum()), len(g)
            lo, hi = _wilson(k, n)
            assert row[f"k_{name}"] == k and row.n == n == 4
            assert row[f"rate_{name}"] == pytest.approx(k / n)
            assert row[f"rate_{name}_lo"] == pytest.approx(lo, abs=1e-12)
            assert row[f"rate_{name}_hi"] == pytest.approx(hi, abs=1e-12)
        related = [c for c in df.columns if c.startswith("rate_related_")
                   and not c.endswith(("_lo", "_hi"))]
        assert sum(row[c] for c in related) == pytest.approx(1.0)
        assert row.bumps_mean == pytest.approx(g.bumps.mean())
        first = seeds[seeds.epoch == 0]
        assert row.bumps_mean_before == pytest.approx(first.bumps.mean())


def test_callback_aggregates_the_sweep(sweep):
    sweep_dir, proc = sweep
    df = pd.read_parquet(sweep_dir / "aggregate.parquet")
    _check_table(df, sweep_dir)
    assert "4 finished job(s)" in proc.stdout
    png = sweep_dir / "figures" / "detection_rate_vs_surprise.alpha.png"
    img = mpimg.imread(png)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_acslwl_aggregate_on_the_sweep(sweep, tmp_path):
    sweep_dir, _ = sweep
    out = tmp_path / "agg.parquet"
    exe = shutil.which("acslwl-aggregate")
    cmd = [exe] if exe else [sys.executable, "-c",
                             "from acslwl_jax.cli import aggregate; aggregate()"]
    proc = subprocess.run([*cmd, str(sweep_dir), "--out", str(out)], capture_output=True,
                          text=True, timeout=120, env=_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "surprise.alpha" in proc.stdout and "detected %" in proc.stdout
    df = pd.read_parquet(out)
    _check_table(df, sweep_dir)
    proc = subprocess.run([*cmd, str(tmp_path / "nothing-here")], capture_output=True, text=True,
                          timeout=120, env=_env())
    assert proc.returncode == 2
    assert "acslwl-aggregate: error:" in proc.stderr and "does not exist" in proc.stderr


def test_resume_runs_only_the_unfinished_job(sweep, tmp_path):
    src, _ = sweep
    sweep_dir = tmp_path / "resumed"
    shutil.copytree(src, sweep_dir)  # copy2: the mtimes are kept
    jobs = _jobs(sweep_dir)
    killed = jobs[1]
    (killed / "DONE").unlink()  # as if the job was killed before its last write
    (killed / "seeds.parquet").unlink()
    mtimes = {j: (j / "seeds.parquet").stat().st_mtime_ns for j in jobs if j != killed}

    from acslwl_jax.output.aggregate import aggregate_directory

    partial = aggregate_directory(sweep_dir, out=tmp_path / "partial.parquet", figures=False)
    assert partial.job.nunique() == 3 and partial.attrs["unfinished"] == [killed.name]

    proc = _acslwl_run(["-m", *SWEEP, *JOBLIB, f"hydra.sweep.dir={sweep_dir}"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    assert proc.stdout.count("skipped (output.resume=true)") == 3
    assert (killed / "DONE").is_file() and (killed / "seeds.parquet").is_file()
    for j, before in mtimes.items():
        assert (j / "seeds.parquet").stat().st_mtime_ns == before, j
    df = pd.read_parquet(sweep_dir / "aggregate.parquet")
    _check_table(df, sweep_dir)


def test_failed_aggregation_is_loud_and_exits_2(sweep, tmp_path):
    """Every job is finished (skipped on the re-launch), but the aggregate table cannot be written (a
    directory holds its name), so the callback's aggregation fails. A job damaged after its DONE
    stops the re-launch itself, with one line naming the file (resume checks DONE's manifest)."""
    src, _ = sweep
    sweep_dir = tmp_path / "damaged-sweep"
    shutil.copytree(src, sweep_dir)
    (sweep_dir / "aggregate.parquet").unlink()
    (sweep_dir / "aggregate.parquet").mkdir()
    proc = _acslwl_run(["-m", *SWEEP, f"hydra.sweep.dir={sweep_dir}"], cwd=tmp_path, timeout=120)
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "acslwl-run: error:" in proc.stderr and "aggregating" in proc.stderr
    assert "cannot write" in proc.stderr and f"acslwl-aggregate {sweep_dir}" in proc.stderr
    (_jobs(sweep_dir)[0] / "seeds.parquet").write_bytes(b"not a parquet file")
    proc = _acslwl_run(["-m", *SWEEP, f"hydra.sweep.dir={sweep_dir}"], cwd=tmp_path, timeout=120)
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"acslwl-run: error: {_jobs(sweep_dir)[0]} is damaged: seeds.parquet has 18 bytes" in proc.stderr
