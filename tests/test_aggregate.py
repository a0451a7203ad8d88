"""Aggregation across jobs, on hand-made job directories with known counts (no JAX run)."""

import json
import math
import pathlib

import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from acslwl_jax import cli
from acslwl_jax.callbacks import SweepCallback, colliding_job_dirs, parallel_jobs
from acslwl_jax.output import aggregate, store
from acslwl_jax.output.tables import SEED_COLUMNS

Z = 1.959963984540054


def hand_wilson(k, n):
    """Wilson score interval, written out independently of acslwl_jax.output.tables."""
    p = k / n
    centre = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    half = Z / (1 + Z * Z / n) * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def seeds_frame(n_seeds=10, n_epochs=2, detected=((7,), (3,)), related=None, structure=None,
                bumps=None):
    """A seeds table: in epoch e the first detected[e][0] seeds are detected."""
    rows = []
    for s in range(n_seeds):
        for e in range(n_epochs):
            row = {c: 0 for c in SEED_COLUMNS}
            row.update(seed=s, epoch=e, epoch_active=True, hv_active=e > 0 and s < 7,
                       steps=100 - s, reached=s % 2 == 0, bumps=(bumps or {}).get((s, e), s + e),
                       right_share=0.5, detected=s < detected[e][0],
                       related_set=(related or {}).get((s, e), "BT" if s < detected[e][0] else
                                                       "none"),
                       hv_added=e == 0 and s < 7,
                       structure_set=(structure or {}).get(s, "BT" if s < 7 else "none"))
            rows.append(row)
    return pd.DataFrame(rows)


def seal(path: pathlib.Path) -> pathlib.Path:
    """Write DONE as a commit does (store.RunDirectory.commit): the manifest of the job's files and
    run.json's configuration with its hash."""
    config = json.loads((path / "run.json").read_text()).get("config") or {}
    files = {k: v for k, v in store.manifest(path).items() if k not in (store.DONE, store.OWNED, store.LOCK)}
    (path / store.DONE).write_text(json.dumps({"format": store.DONE_FORMAT, "config": config,
                                               "config_hash": store.config_hash(config), "files": files}))
    return path


def make_job(path: pathlib.Path, overrides=(), seeds=None, done=True, name="study"):
    """A job directory; its run.json's configuration holds the overrides' values (as a resolved
    configuration would), so jobs with different overrides have different configurations."""
    path.mkdir(parents=True, exist_ok=True)
    (seeds if seeds is not None else seeds_frame()).to_parquet(path / "seeds.parquet")
    config: dict = {"experiment": {"name": name}}
    for key, value in aggregate.parse_overrides(overrides).items():
        *parents, leaf = key.split(".")
        node = config
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    run = {"config": config, "overrides": list(overrides), "wall_time_s": 1.5, "seed_steps_per_s": 1000.0}
    (path / "run.json").write_text(json.dumps(run))
    (path / ".hydra").mkdir(exist_ok=True)
    if done:
        seal(path)
    return path


def test_rates_match_a_hand_computation(tmp_path):
    make_job(tmp_path / "job")
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    assert list(df.epoch) == [0, 1] and (df.n_seeds == 10).all() and (df.n == 10).all()
    e0, e1 = df.iloc[0], df.iloc[1]
    assert (e0.k_detected, e1.k_detected) == (7, 3)
    assert e0.rate_detected == pytest.approx(0.7)
    lo, hi = hand_wilson(7, 10)
    assert (e0.rate_detected_lo, e0.rate_detected_hi) == pytest.approx((lo, hi), abs=1e-12)
    assert (e0.rate_detected_lo, e0.rate_detected_hi) == pytest.approx((0.3968, 0.8922), abs=1e-4)
    lo, hi = hand_wilson(3, 10)
    assert (e1.rate_detected_lo, e1.rate_detected_hi) == pytest.approx((lo, hi), abs=1e-12)
    assert e0.rate_hv_added == pytest.approx(0.7) and e1.rate_hv_added == 0.0
    assert (e1.rate_hv_added_lo, e1.rate_hv_added_hi) == pytest.approx(hand_wilson(0, 10))
    assert e1.rate_hv_active == pytest.approx(0.7) and e1.n_hv_active == 7
    assert e0.rate_reached == pytest.approx(0.5) and e1.rate_reached_before == pytest.approx(0.5)
    assert e0.rate_structure_BT == pytest.approx(0.7)
    assert e1.rate_structure_none == pytest.approx(0.3)
    assert e0.rate_related_BT == pytest.approx(0.7) and e1.rate_related_BT == pytest.approx(0.3)
    assert e0.bumps_mean == pytest.approx(4.5) and e1.bumps_mean == pytest.approx(5.5)
    assert e1.bumps_mean_before == pytest.approx(4.5)
    assert e0.bumps_sem == pytest.approx(np.std(np.arange(10), ddof=1) / math.sqrt(10))
    assert e0.steps_mean == pytest.approx(95.5) and e0.wall_time_s == 1.5
    assert (tmp_path / "aggregate.parquet").is_file()


def test_override_columns_are_parsed_and_typed(tmp_path):
    make_job(tmp_path / "a", overrides=["+sweep=[alpha,tiny]", "surprise.alpha=0.01",
                                        "surprise.detect_threshold=null", "surprise.test=pooled",
                                        "em.update_hv0=true", "env.barrier_start=[4.5,1.5]",
                                        "experiment.n_seeds=10", "++output.progress=false"])
    make_job(tmp_path / "b", overrides=["+sweep=[alpha,tiny]", "surprise.alpha=1e-1",
                                        "surprise.detect_threshold=0.9", "surprise.test=per_step",
                                        "em.update_hv0=false", "env.barrier_start=[4.5,3.0]",
                                        "experiment.n_seeds=10", "++output.progress=false"])
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    assert "sweep" not in df.columns and "+sweep" not in df.columns
    assert df["surprise.alpha"].dtype == np.float64
    assert sorted(df["surprise.alpha"].unique()) == [0.01, 0.1]
    assert df["surprise.detect_threshold"].isna().sum() == 2  # null -> missing, 2 epochs of job a
    assert df["em.update_hv0"].dtype == bool and df["experiment.n_seeds"].dtype == np.int64
    assert set(df["env.barrier_start"]) == {"[4.5,1.5]", "[4.5,3.0]"}
    assert "output.progress" not in df.columns  # where/how a job wrote is not a factor
    assert set(df.attrs["swept"]) == {"surprise.alpha", "surprise.detect_threshold",
                                      "surprise.test", "em.update_hv0", "env.barrier_start"}
    back = pd.read_parquet(tmp_path / "aggregate.parquet")
    pd.testing.assert_frame_equal(back, df, check_like=False)


def test_set_columns_are_the_union_over_jobs(tmp_path):
    make_job(tmp_path / "a", overrides=["x.k=1"])
    related = {(s, 0): "D+BT" for s in range(4)}
    make_job(tmp_path / "b", overrides=["x.k=2"],
             seeds=seeds_frame(related=related, structure={s: "D+BT" for s in range(5)}))
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    rate_cols = [c for c in df.columns if c.startswith("rate_related_") and not
                 c.endswith(("_lo", "_hi"))]
    assert set(rate_cols) == {"rate_related_BT", "rate_related_D+BT", "rate_related_none"}
    assert np.allclose(df[rate_cols].sum(axis=1), 1.0)
    a0 = df[(df.job == "a") & (df.epoch == 0)].iloc[0]
    assert a0["rate_related_D+BT"] == 0.0 and a0["k_related_D+BT"] == 0
    assert a0["rate_related_D+BT_hi"] == pytest.approx(hand_wilson(0, 10)[1])
    b0 = df[(df.job == "b") & (df.epoch == 0)].iloc[0]
    assert b0["rate_related_D+BT"] == pytest.approx(0.4)
    assert b0["rate_structure_D+BT"] == pytest.approx(0.5)
    s_cols = [c for c in df.columns if c.startswith("rate_structure_") and not
              c.endswith(("_lo", "_hi"))]
    assert np.allclose(df[s_cols].sum(axis=1), 1.0)


def test_nested_directories_and_unfinished_jobs(tmp_path):
    make_job(tmp_path / "2026-01-01_00-00-00" / "x.a=1", overrides=["x.a=1"])
    make_job(tmp_path / "2026-01-01_00-00-00" / "x.a=2", overrides=["x.a=2"], done=False)
    started = tmp_path / "2026-01-02_00-00-00" / "x.a=3"
    (started / ".hydra").mkdir(parents=True)  # launched, nothing written yet
    (tmp_path / "2026-01-02_00-00-00" / "multirun.yaml").write_text("{}")
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    assert df.job.unique().tolist() == ["2026-01-01_00-00-00/x.a=1"]
    assert df.attrs["unfinished"] == ["2026-01-01_00-00-00/x.a=2", "2026-01-02_00-00-00/x.a=3"]
    text = aggregate.format_table(df)
    assert "2 unfinished job(s) skipped" in text and "x.a=3" in text


def test_a_run_directory_aggregates_to_itself(tmp_path):
    make_job(tmp_path, overrides=["experiment.n_seeds=10"])
    df = aggregate.aggregate_directory(tmp_path, out=tmp_path / "t.parquet", figures=False)
    assert df.job.unique().tolist() == ["."] and (tmp_path / "t.parquet").is_file()


@pytest.mark.parametrize("case", ["missing", "file", "empty", "only-unfinished", "bad-parquet",
                                  "bad-json", "no-run-json", "wrong-columns"])
def test_errors_are_clear(case, tmp_path):
    root = tmp_path / "sweep"
    match = {"missing": "does not exist", "file": "not a directory", "empty": "no finished job",
             "only-unfinished": "1 unfinished", "bad-parquet": "cannot read .*seeds.parquet",
             "bad-json": "cannot read .*run.json", "no-run-json": "has no run.json",
             "wrong-columns": "lacks the columns"}[case]
    if case == "file":
        root.write_text("x")
    elif case != "missing":
        root.mkdir()
    if case == "only-unfinished":
        make_job(root / "j", done=False)
    elif case in ("bad-parquet", "bad-json", "no-run-json", "wrong-columns"):
        job = make_job(root / "j")
        if case == "bad-parquet":
            (job / "seeds.parquet").write_bytes(b"PAR1 truncated")
        elif case == "bad-json":
            (job / "run.json").write_text("{not json")
        elif case == "no-run-json":
            (job / "run.json").unlink()
        else:
            pd.DataFrame({"seed": [0], "epoch": [0]}).to_parquet(job / "seeds.parquet")
        # Changed after DONE: the manifest check names the file first (issue 22) ...
        name = "run.json" if "json" in case else "seeds.parquet"
        with pytest.raises(aggregate.AggregateError, match=rf"j is damaged: {name} (has|is missing)"):
            aggregate.aggregate_directory(root)
        with pytest.raises(aggregate.AggregateError, match=match):  # ... and unchecked, the reader does
            aggregate.aggregate_directory(root, verify=False)
        return
    with pytest.raises(aggregate.AggregateError, match=match):
        aggregate.aggregate_directory(root)


def test_cli_prints_the_table_and_exits_2_on_error(tmp_path, capsys):
    make_job(tmp_path / "s" / "x.a=1", overrides=["x.a=1"])
    make_job(tmp_path / "s" / "x.a=2", overrides=["x.a=2"])
    cli.aggregate([str(tmp_path / "s")])
    out = capsys.readouterr().out
    assert "2 finished job(s)" in out and "x.a" in out and "detected %" in out
    assert "70.0 [ 39.7,  89.2]" in out  # 7/10 with its Wilson interval
    with pytest.raises(SystemExit) as err:
        cli.aggregate([str(tmp_path / "nope")])
    assert err.value.code == 2
    assert "acslwl-aggregate: error:" in capsys.readouterr().err


def test_sweep_figures_detection_for_swept_numeric_columns_only(tmp_path):
    for a, t in ((0.01, "pooled"), (0.1, "per_step")):
        make_job(tmp_path / f"a={a},t={t}", overrides=[f"surprise.alpha={a}", f"surprise.test={t}"])
    df = aggregate.aggregate_directory(tmp_path)
    figs = sorted(p.name for p in (tmp_path / "figures").iterdir())
    # detection rate only against the numeric column; related sets against both; the learning curves
    # of every configuration (no claims: these hand-made jobs have no summary.json)
    assert figs == ["detection_rate_vs_surprise.alpha.png", "learning_curves.png",
                    "related_sets_vs_surprise.alpha.png", "related_sets_vs_surprise.test.png"]
    assert sorted(df.attrs["figures"]) == [str(tmp_path / "figures" / f) for f in figs]
    for f in figs:
        assert mpimg.imread(tmp_path / "figures" / f).shape[2] in (3, 4)


def test_figures_are_never_written_through_a_link(tmp_path):
    for a in (0.01, 0.1):
        make_job(tmp_path / "s" / f"a={a}", overrides=[f"surprise.alpha={a}"])
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "s" / "figures").symlink_to(elsewhere)
    with pytest.raises(aggregate.AggregateError, match="figures is a symbolic link"):
        aggregate.aggregate_directory(tmp_path / "s")
    assert list(elsewhere.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# The Hydra callback, called directly


def _cfg(sweep_dir, launcher="hydra._internal.core_plugins.basic_launcher.BasicLauncher",
         n_jobs=None, params=None, task=()):
    launcher_cfg = {"_target_": launcher}
    if n_jobs is not None:
        launcher_cfg["n_jobs"] = n_jobs
    return OmegaConf.create({"hydra": {
        "sweep": {"dir": str(sweep_dir), "subdir": "${hydra.job.override_dirname}"},
        "launcher": launcher_cfg,
        "sweeper": {"_target_": "hydra._internal.core_plugins.basic_sweeper.BasicSweeper",
                    "params": params or {}},
        "overrides": {"task": list(task)},
        "job": {"config": {"override_dirname": {"kv_sep": "=", "item_sep": ",",
                                                "exclude_keys": ["experiment.seed", "sweep"]}}},
    }})


def test_callback_aggregates_on_multirun_end(tmp_path, capsys):
    make_job(tmp_path / "x.a=1", overrides=["x.a=1"])
    SweepCallback().on_multirun_end(config=_cfg(tmp_path))
    assert (tmp_path / "aggregate.parquet").is_file()
    assert "1 finished job(s)" in capsys.readouterr().out


def test_callback_failure_is_loud(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        SweepCallback().on_multirun_end(config=_cfg(tmp_path / "missing"))
    assert err.value.code == 2
    msg = capsys.readouterr().err
    assert "acslwl-run: error:" in msg and "does not exist" in msg and "acslwl-aggregate" in msg
    SweepCallback(strict=False).on_multirun_end(config=_cfg(tmp_path / "missing"))
    assert "acslwl-run: error:" in capsys.readouterr().err
    SweepCallback(aggregate=False).on_multirun_end(config=_cfg(tmp_path / "missing"))
    assert capsys.readouterr().err == ""


def test_callback_sets_the_launcher_environment(tmp_path, monkeypatch):
    import os

    for var in ("XLA_PYTHON_CLIENT_PREALLOCATE", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    cfg = _cfg(tmp_path, launcher="hydra_plugins.hydra_joblib_launcher.joblib_launcher."
               "JoblibLauncher", n_jobs=2)
    SweepCallback().on_multirun_start(config=cfg)
    assert os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    assert os.environ["OMP_NUM_THREADS"] == "4" and os.environ["MKL_NUM_THREADS"] == "4"
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    SweepCallback().on_multirun_start(config=cfg)
    assert os.environ["OMP_NUM_THREADS"] == "3"  # a user's setting wins
    assert parallel_jobs(-1, 8) == 8 and parallel_jobs(-2, 8) == 7 and parallel_jobs(None, 8) == 1


def test_colliding_job_directories_are_detected(tmp_path):
    assert colliding_job_dirs(_cfg(tmp_path, task=["experiment.seed=0,1,2"])) == {"": 3}
    assert colliding_job_dirs(_cfg(tmp_path, task=["experiment.seed=0,1", "x.a=1,2"])) == \
        {"x.a=1": 2, "x.a=2": 2}
    assert colliding_job_dirs(_cfg(tmp_path, params={"x.a": "1,2"},
                                   task=["+sweep=alpha"])) == {}
    with pytest.raises(SystemExit) as err:
        SweepCallback().on_multirun_start(config=_cfg(tmp_path, task=["experiment.seed=0,1"]))
    assert err.value.code == 2


def test_claim_columns_come_from_each_jobs_summary(tmp_path):
    """claim<id>_verdict/_stat/_lo/_hi per job from summary.json["claims"]; missing: None / nan."""
    claims = [{"id": i, "name": f"c{i}", "verdict": "holds" if i % 2 else "fails", "statistic": 0.1 * i,
               "lo": 0.05 * i, "hi": 0.2 * i, "n": 10, "measure": ""} for i in range(8)]
    a = make_job(tmp_path / "a", overrides=["surprise.alpha=0.1"])
    (a / "summary.json").write_text(json.dumps({"claims": claims}))
    make_job(tmp_path / "b", overrides=["surprise.alpha=0.2"])  # a run written before claims
    df = aggregate.aggregate_directory(tmp_path, out=tmp_path / "t.parquet", figures=False)
    ra, rb = df[df.job == "a"].iloc[0], df[df.job == "b"].iloc[0]
    for i in range(8):
        assert ra[f"claim{i}_verdict"] == ("holds" if i % 2 else "fails")
        assert ra[f"claim{i}_stat"] == pytest.approx(0.1 * i) and ra[f"claim{i}_hi"] == pytest.approx(0.2 * i)
        assert pd.isna(rb[f"claim{i}_verdict"]) and math.isnan(rb[f"claim{i}_stat"])
