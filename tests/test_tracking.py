"""+logger=mlflow: a 2-job tiny sweep becomes one MLflow experiment with 2 runs, their params (the
resolved config), metrics (rates, claims, margins) and the learning curve as steps."""

import subprocess
import sys

import pytest

from acslwl_jax import tracking
from acslwl_jax.callbacks import MLflowCallback


def test_without_mlflow_the_command_stops_with_one_line(monkeypatch, capsys):
    monkeypatch.setattr(tracking, "available", lambda: False)
    with pytest.raises(SystemExit) as err:
        MLflowCallback().on_multirun_start(None)
    assert err.value.code == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("acslwl-run: error: +logger=mlflow needs the mlflow package") and "[track]" in line


def test_a_two_job_sweep_is_one_experiment_of_two_runs(tmp_path):
    mlflow = pytest.importorskip("mlflow", reason="mlflow is not installed (the [track] extra: "
                                                  "python3 -m pip install -e '.[track]')")
    sweep, uri = tmp_path / "sweep", f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = subprocess.run(
        [sys.executable, "-m", "acslwl_jax.cli", "-m", "+sweep=tiny", "surprise.alpha=0.05,0.2", "+logger=mlflow",
         f"hydra.sweep.dir={sweep}", f"hydra.callbacks.mlflow.tracking_uri={uri}",
         "hydra.callbacks.sweep.figures=false", "output.figures=true"],
        capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 run(s) logged in experiment 'default/sweep'" in proc.stdout
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(experiment_names=["default/sweep"])
    assert len(runs) == 2
    assert sorted(runs["params.surprise.alpha"]) == ["0.05", "0.2"]
    assert set(runs["params.surprise.detect_threshold"]) == {"null"}
    assert set(runs["params.experiment.n_seeds"]) == {"4"}
    assert set(runs["tags.mlflow.runName"]) == {"surprise.alpha=0.05", "surprise.alpha=0.2"}
    for col in ("metrics.detection_rate_epoch0", "metrics.detection_rate_epoch0.lo", "metrics.hv_added_rate",
                "metrics.claim1.statistic", "metrics.claim1.margin", "metrics.objective", "metrics.curve.bumps"):
        assert runs[col].notna().all(), col
    assert set(runs["tags.claim1.verdict"]) <= {"holds", "fails", "undetermined"}
    client = mlflow.MlflowClient(tracking_uri=uri)
    rid = runs.run_id.iloc[0]
    curve = client.get_metric_history(rid, "curve.bumps")
    assert sorted(m.step for m in curve) == [0, 1]  # one step per epoch (+sweep=tiny: 2 epochs)
    artifacts = {a.path for a in client.list_artifacts(rid)}
    assert {"summary.json", "run.json", "figures"} <= artifacts
    assert (tmp_path / "mlruns").is_dir() and not (sweep / "mlruns").exists()  # beside the sqlite store
    # logging the sweep again (a resumed sweep) adds nothing: each DONE run id is logged once
    assert tracking.log_sweep(sweep, "default/sweep", tracking_uri=uri) == []
    assert len(mlflow.search_runs(experiment_names=["default/sweep"])) == 2
