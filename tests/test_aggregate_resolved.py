"""Aggregation from run.json's resolved config, null lines kept, failed and missing jobs reported."""

import json
import pathlib

import numpy as np
import pandas as pd
from omegaconf import OmegaConf
from test_aggregate import make_job, seal, seeds_frame

from acslwl_jax.config import config_to_dict, load_config
from acslwl_jax.output import aggregate, plots, store


def resolved_job(path, overrides, **config):
    """A job whose run.json holds the full resolved config of ``config`` (dotted keys)."""
    make_job(path, overrides=overrides)
    run = json.loads((path / "run.json").read_text())
    run["config"] = config_to_dict(load_config(overrides={"experiment.name": "alpha", **config}))
    (path / "run.json").write_text(json.dumps(run))
    return seal(path)


def alpha_grid(root):
    for alpha in (0.01, 0.05):
        for thr in (None, 0.9):
            name = f"surprise.alpha={alpha},surprise.detect_threshold={'null' if thr is None else thr}"
            resolved_job(root / name, [f"surprise.alpha={alpha}"],
                         **{"surprise.alpha": alpha, "surprise.detect_threshold": thr})


def test_columns_come_from_the_resolved_config(tmp_path):
    """Only surprise.alpha is on the command line; detect_threshold differs in the resolved configs
    (null vs 0.9) and becomes a column too, null kept as a missing value, not 'unset'."""
    alpha_grid(tmp_path)
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    assert {"surprise.alpha", "surprise.detect_threshold"} <= set(df.columns)
    assert "output.dir" not in df.columns and "experiment.n_seeds" not in df.columns  # not varying
    thr = df[df.epoch == 0]["surprise.detect_threshold"]
    assert thr.isna().sum() == 2 and (thr == 0.9).sum() == 2
    assert set(df.attrs["swept"]) == {"surprise.alpha", "surprise.detect_threshold"}


def test_the_figure_keeps_the_null_lines(tmp_path):
    """Under pandas 3 a groupby on a key with NaN dropped the detect_threshold=null line."""
    alpha_grid(tmp_path)
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    fig = plots.aggregate_figure(df, "surprise.alpha")
    labels = sorted(c.get_label() for c in fig.axes[0].containers)
    assert labels == ["surprise.detect_threshold=0.9", "surprise.detect_threshold=null"]


def test_a_resolved_value_wins_over_the_command_line_text(tmp_path):
    resolved_job(tmp_path / "a", ["env.barrier_start=[4.5,1.5]"], **{"env.barrier_start": [4.5, 1.5]})
    resolved_job(tmp_path / "b", ["env.barrier_start=[4.5, 3]"], **{"env.barrier_start": [4.5, 3.0]})
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    assert set(df["env.barrier_start"]) == {"[4.5,1.5]", "[4.5,3.0]"}


def test_failed_and_missing_jobs_are_reported(tmp_path):
    make_job(tmp_path / "surprise.alpha=0.01", overrides=["surprise.alpha=0.01"])
    bad = tmp_path / "surprise.alpha=0.05"
    bad.mkdir()
    try:
        raise FloatingPointError("NaN in the EM log-likelihood")
    except FloatingPointError as err:
        store.mark_failed(bad, err)
    hydra = {"hydra": {"sweep": {"dir": str(tmp_path), "subdir": "${hydra.job.override_dirname}"},
                       "sweeper": {"_target_": "hydra._internal.core_plugins.basic_sweeper.BasicSweeper",
                                   "params": None},
                       "overrides": {"task": ["surprise.alpha=0.01,0.05,0.1"]},
                       "job": {"config": {"override_dirname": {"kv_sep": "=", "item_sep": ",",
                                                                "exclude_keys": ["output.dir"]}}}}}
    OmegaConf.save(OmegaConf.create(hydra), tmp_path / "multirun.yaml")
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    assert df.attrs["finished"] == ["surprise.alpha=0.01"]
    assert [f["job"] for f in df.attrs["failed"]] == ["surprise.alpha=0.05"]
    assert df.attrs["failed"][0]["error"] == "FloatingPointError"
    assert df.attrs["missing"] == ["surprise.alpha=0.1"]
    text = aggregate.format_table(df)
    assert "surprise.alpha=0.05: FloatingPointError: NaN in the EM log-likelihood" in text
    assert "1 job(s) of the sweep (multirun.yaml) never started:\n  surprise.alpha=0.1" in text


def test_no_finished_job_names_the_failures(tmp_path):
    bad = tmp_path / "job"
    bad.mkdir()
    store.mark_failed(bad, RuntimeError("boom"))
    try:
        aggregate.aggregate_directory(tmp_path, figures=False)
    except aggregate.AggregateError as err:
        assert "1 failed job(s): job: RuntimeError: boom" in str(err)
    else:  # pragma: no cover
        raise AssertionError("expected AggregateError")


def test_seed_tables_with_a_dictionary_still_aggregate(tmp_path):
    path = tmp_path / "job"
    make_job(path)
    store.write_parquet(seeds_frame(), path / "seeds.parquet", table="seeds")
    seal(path)
    df = aggregate.aggregate_directory(tmp_path, figures=False)
    assert np.allclose(df.rate_detected, [0.7, 0.3])
    assert isinstance(pd.read_parquet(path / "seeds.parquet"), pd.DataFrame)


def test_null_survives_load_sweep_with_its_effective_value(tmp_path):
    """surprise.detect_threshold=null stays null (pd.NA in a Float64 column, not NaN, so isna() and
    groupby(dropna=False) see it), and surprise.detect_threshold_effective holds 1 - alpha/2 there."""
    import acslwl_jax as ax

    alpha_grid(tmp_path)
    df = ax.load_sweep(tmp_path)
    thr = df["surprise.detect_threshold"]
    assert str(thr.dtype) == "Float64"
    null = thr.isna().to_numpy()
    assert null.sum() == len(df) // 2 and all(v is pd.NA for v in thr[null])
    assert set(thr[~null]) == {0.9}
    eff = df["surprise.detect_threshold_effective"]
    alpha = df["surprise.alpha"].astype(float)
    np.testing.assert_allclose(eff[null].astype(float), 1 - alpha[null] / 2)
    np.testing.assert_allclose(eff[~null].astype(float), 0.9)
    assert df.groupby(["surprise.alpha", "surprise.detect_threshold_effective"]).ngroups == 4
    assert df.groupby(["surprise.alpha", "surprise.detect_threshold"], dropna=False).ngroups == 4
    assert (df["experiment.control_effective"] == "no_fence").all() and df["experiment.control"].isna().all()
    assert df.attrs["root"] == str(tmp_path)


def test_aggregate_sweep_reads_and_write_aggregate_writes(tmp_path):
    import acslwl_jax as ax

    alpha_grid(tmp_path)
    df = ax.aggregate_sweep(tmp_path)
    assert len(df) == 8 and not (tmp_path / "aggregate.parquet").exists() and not (tmp_path / "figures").exists()
    written = ax.write_aggregate(tmp_path)
    assert (tmp_path / "aggregate.parquet").is_file()
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "aggregate.parquet"), df, check_dtype=False)
    names = sorted(pathlib.Path(f).name for f in written.attrs["figures"])
    assert "learning_curves.png" in names and "related_sets_vs_surprise.alpha.png" in names
    assert "detection_rate_vs_surprise.alpha.png" in names
