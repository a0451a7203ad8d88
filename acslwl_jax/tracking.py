"""Experiment tracking: finished run directories as MLflow runs (``acslwl-run ... +logger=mlflow``).

A run directory (its ``DONE``, ``run.json``, ``summary.json``, ``seeds.parquet`` and ``figures/``) is
logged as one MLflow run by :func:`log_run`; a sweep directory as one MLflow *experiment* holding one
run per finished job (:func:`log_sweep`). Each run gets:

* **params**: the resolved configuration, every key by its dotted name (``surprise.alpha``; ``null``,
  ``true``/``false`` and lists as in YAML / JSON), so runs can be filtered and compared by any key;
* **metrics**: the summary's rates with their Wilson bounds (``detection_rate_epoch0``,
  ``detection_rate_epoch0.lo`` / ``.hi``, ``hv_added_rate``, ``structure.<SET>``,
  ``related_epoch0.<SET>``; ``+`` in a set name becomes ``_``), ``before.*`` / ``after.*`` behaviour,
  the convergence numbers (``convergence.converged_share`` with its bounds, ...),
  ``learning_curve.improved_share`` with its bounds, per claim on the final model ``claim<id>.holds``
  (1 / 0; absent when undetermined) and at the first epoch with the HV ``claim<id>.first_holds``,
  ``claim<id>.statistic``, ``.lo``, ``.hi`` and ``claim<id>.margin`` (the signed distance to its
  threshold, :func:`acslwl_jax.output.objective.claim_margin`), ``claims.holding`` and ``objective``,
  and ``wall_time_s`` / ``seed_steps_per_s``;
* **the learning curve as steps** (step = epoch): ``curve.bumps`` (mean) with ``curve.bumps.lo`` /
  ``.hi``, ``curve.reached`` with its bounds, ``curve.n_active`` (seeds still learning);
* **tags**: ``claim<id>.verdict``, the run directory, the job, the configuration hash, the run id
  of ``DONE`` (a run already logged is skipped, so a resumed sweep logs only its new jobs), the
  overrides and the git revision;
* **artifacts**: ``summary.json``, ``run.json`` and ``figures/*.png``.

Where the runs go: ``tracking_uri`` (the callback's ``hydra.callbacks.mlflow.tracking_uri``), else the
``MLFLOW_TRACKING_URI`` environment variable, else MLflow's own default local store in the working
directory (MLflow >= 3: ``./mlflow.db`` with the artifacts under ``./mlruns/``; MLflow 2: the
``./mlruns/`` file store), which ``mlflow ui`` started in the same directory opens. A
``sqlite:///PATH`` store keeps the artifacts of the experiments it creates in ``mlruns/`` beside
``PATH``.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import re
import time
from collections.abc import Iterable, Mapping
from typing import Any

INSTALL_HINT = 'python3 -m pip install -e ".[track]"  (or: python3 -m pip install mlflow)'
MAX_BATCH = 100  # MLflow's limit of params (and tags) per log_batch call; metrics: 1000


def available() -> bool:
    """Whether mlflow can be imported."""
    import importlib.util

    return importlib.util.find_spec("mlflow") is not None


def _name(text: str) -> str:
    """A metric / param / tag name MLflow accepts (letters, digits, ``_ - . / :`` and spaces)."""
    return re.sub(r"[^A-Za-z0-9_\-. :/]", "_", str(text))


def _text(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple | dict):
        return json.dumps(list(value) if isinstance(value, tuple) else value, separators=(",", ":"))
    return str(value)


def run_params(config: Mapping[str, Any]) -> dict[str, str]:
    """The resolved configuration (``run.json["config"]``) as MLflow params: ``{dotted key: text}``."""
    from acslwl_jax.output import store

    return {_name(k): _text(v) for k, v in store.flatten(config).items()}


def _finite(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _rate(out: dict, name: str, rate: Mapping | None, bounds: bool = True) -> None:
    if not isinstance(rate, Mapping):
        return
    for key, suffix in (("rate", ""), ("lo", ".lo"), ("hi", ".hi")) if bounds else (("rate", ""),):
        v = _finite(rate.get(key))
        if v is not None:
            out[_name(name + suffix)] = v


def run_metrics(summary: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> dict[str, float]:
    """The summary's numbers as MLflow metrics (see the module docstring); non-finite values left out."""
    from acslwl_jax.output import objective

    out: dict[str, float] = {}
    for key in ("detection_rate_epoch0", "detection_rate_any_epoch", "hv_added_rate"):
        _rate(out, key, summary.get(key))
    for s, r in (summary.get("structure_sets") or {}).items():
        _rate(out, f"structure.{s}", r, bounds=False)
    for s, r in (summary.get("related_sets_epoch0") or {}).items():
        _rate(out, f"related_epoch0.{s}", r, bounds=False)
    for when in ("before", "after"):
        block = summary.get(when) or {}
        for key in ("bumps", "steps", "fence_steps", "right_share"):
            v = _finite((block.get(key) or {}).get("mean"))
            if v is not None:
                out[f"{when}.{key}"] = v
        _rate(out, f"{when}.reached", block.get("reached"), bounds=False)
    control = summary.get("control_no_fence") or {}
    _rate(out, "control.detection_rate", control.get("detection_rate"))
    for key, value in (summary.get("convergence") or {}).items():
        if key == "stop_selection":  # replays - convergence epoch: paired mean differences
            for what in ("bumps", "reached"):
                for part in ("value", "lo", "hi"):
                    v = _finite(((value or {}).get(what) or {}).get(part))
                    if v is not None:
                        out[_name(f"convergence.stop_selection.{what}" + ("" if part == "value" else f".{part}"))] = v
            continue
        if isinstance(value, Mapping):  # converged_share, not_converged_share: rates
            _rate(out, f"convergence.{key}", value)
            continue
        v = _finite(value) if not isinstance(value, bool) else None
        if v is not None:
            out[_name(f"convergence.{key}")] = v
    _rate(out, "learning_curve.improved_share", (summary.get("learning_curve") or {}).get("improved_share"))
    for key, suffix in (("claims_first", "first"), ("claims_last", "last")):  # beside the final claims
        for c in summary.get(key) or []:
            if c.get("verdict") in ("holds", "fails"):
                out[f"claim{c.get('id')}.{suffix}_holds"] = 1.0 if c["verdict"] == "holds" else 0.0
    claims = summary.get("claims") or []
    for c in claims:
        cid = c.get("id")
        if c.get("verdict") in ("holds", "fails"):
            out[f"claim{cid}.holds"] = 1.0 if c["verdict"] == "holds" else 0.0
        for key in ("statistic", "lo", "hi"):
            v = _finite(c.get(key))
            if v is not None:
                out[f"claim{cid}.{key}"] = v
        out[f"claim{cid}.margin"] = float(objective.claim_margin(c))
    if claims:
        out["claims.holding"] = float(objective.n_holding(claims))
        out["objective"] = float(objective.objective(claims))
    for key in ("wall_time_s", "seed_steps_per_s", "first_call_s"):
        v = _finite((info or {}).get(key))
        if v is not None:
            out[key] = v
    return out


def curve_steps(curve) -> list[tuple[str, float, int]]:
    """The learning curve (:func:`acslwl_jax.output.plots.learning_curve`'s table) as
    ``(metric, value, step = epoch)`` triples."""
    names = {"bumps_mean": "curve.bumps", "bumps_lo": "curve.bumps.lo", "bumps_hi": "curve.bumps.hi",
             "reached_rate": "curve.reached", "reached_lo": "curve.reached.lo", "reached_hi": "curve.reached.hi",
             "n_active": "curve.n_active"}
    out = []
    for _, row in curve.iterrows():
        for col, name in names.items():
            v = _finite(row.get(col))
            if v is not None:
                out.append((name, v, int(row["epoch"])))
    return out


def run_tags(run_dir: pathlib.Path, info: Mapping, summary: Mapping, done: Mapping | None,
             job: str | None = None) -> dict[str, str]:
    """The tags of a run: verdicts, where it is, what it is (see the module docstring)."""
    tags = {"acslwl.run_dir": str(run_dir.resolve()), "acslwl.job": job or run_dir.name,
            "acslwl.overrides": " ".join(info.get("overrides") or []) or "(defaults)"}
    if done:
        for key in ("run_id", "config_hash"):
            if done.get(key):
                tags[f"acslwl.{key}"] = str(done[key])
    if info.get("git_revision"):
        tags["mlflow.source.git.commit"] = str(info["git_revision"])
    for c in summary.get("claims") or []:
        tags[f"claim{c.get('id')}.verdict"] = str(c.get("verdict"))
    for key, suffix in (("claims_first", "first"), ("claims_last", "last")):
        for c in summary.get(key) or []:
            tags[f"claim{c.get('id')}.{suffix}_verdict"] = str(c.get("verdict"))
    return {_name(k): v[:5000] for k, v in tags.items()}


def client(tracking_uri: str | None = None):
    """An ``mlflow.MlflowClient`` for ``tracking_uri``, else ``MLFLOW_TRACKING_URI``, else MLflow's
    default local store."""
    import mlflow

    uri = tracking_uri or os.environ.get("MLFLOW_TRACKING_URI") or None
    return mlflow.MlflowClient(tracking_uri=uri)


def artifact_root(tracking_uri: str | None) -> pathlib.Path | None:
    """Where a new experiment's artifacts go: ``<directory of the database>/mlruns/`` for a
    ``sqlite:///PATH`` store (so a store named on the command line keeps its artifacts beside it);
    None (MLflow's default, ``./mlruns``) otherwise."""
    if tracking_uri and tracking_uri.startswith("sqlite:///"):
        return pathlib.Path(tracking_uri[len("sqlite:///"):]).resolve().parent / "mlruns"
    return None


def experiment_id(mlflow_client, name: str, tags: Mapping[str, str] | None = None) -> str:
    """The id of the MLflow experiment ``name``, created when it does not exist (artifacts under
    :func:`artifact_root` of the client's store when it is a sqlite file)."""
    exp = mlflow_client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    root = artifact_root(getattr(mlflow_client, "tracking_uri", None))
    location = (root / _name(name).replace("/", "_").replace(" ", "_")).as_uri() if root is not None else None
    return mlflow_client.create_experiment(name, artifact_location=location, tags=dict(tags or {}))


def _batches(items: list, size: int) -> Iterable[list]:
    for i in range(0, len(items), size):
        yield items[i:i + size]


def log_run(run_dir: os.PathLike, experiment: str, *, mlflow_client=None, job: str | None = None,
            tracking_uri: str | None = None, verify: bool = True) -> str | None:
    """Log one finished run directory as a run of the MLflow experiment ``experiment``.

    Args:
      run_dir: a run directory holding ``DONE``.
      experiment: the MLflow experiment's name (created when missing).
      mlflow_client: an ``MlflowClient`` (default :func:`client` of ``tracking_uri``).
      job: the run's name in MLflow (default the directory's name).
      verify: check the directory against its ``DONE`` manifest first
        (:func:`acslwl_jax.output.store.check_done`: a damaged run is never logged).

    Returns:
      the MLflow run id, or None when the directory is not finished or its ``DONE`` run id is logged
      in that experiment already.
    """
    from mlflow.entities import Metric, Param, RunTag

    from acslwl_jax.output import plots, store

    d = pathlib.Path(run_dir)
    if not (d / store.DONE).is_file():
        return None
    if verify:
        store.check_done(d)  # Damaged: one line naming the file
    mc = mlflow_client or client(tracking_uri)
    exp_id = experiment_id(mc, experiment)
    done = store.read_done(d) or {}
    if done.get("run_id"):
        seen = mc.search_runs([exp_id], filter_string=f"tags.`acslwl.run_id` = '{done['run_id']}'", max_results=1)
        if len(seen):
            return None
    info = json.loads((d / "run.json").read_text())
    summary = json.loads((d / "summary.json").read_text())
    import pandas as pd

    cols = ["epoch", "bumps", "reached", "epoch_active"]
    try:
        seeds = pd.read_parquet(d / "seeds.parquet", columns=cols)
    except Exception:  # noqa: BLE001 - the curve then comes from the summary alone, if it has one
        seeds = None
    try:
        curve = plots.learning_curve(summary, seeds)
    except ValueError:
        curve = None
    run = mc.create_run(exp_id, run_name=job or d.name, tags=run_tags(d, info, summary, done, job))
    rid = run.info.run_id
    try:
        now = int(time.time() * 1000)
        params = [Param(k, v[:6000]) for k, v in run_params(info.get("config") or {}).items()]
        metrics = [Metric(k, v, now, 0) for k, v in run_metrics(summary, info).items()]
        if curve is not None:
            metrics += [Metric(k, v, now, step) for k, v, step in curve_steps(curve)]
        for batch in _batches(params, MAX_BATCH):
            mc.log_batch(rid, params=batch)
        for batch in _batches(metrics, 1000):
            mc.log_batch(rid, metrics=batch)
        mc.log_batch(rid, tags=[RunTag("acslwl.n_seeds", str(summary.get("n_seeds")))])
        for name in ("summary.json", "run.json"):
            mc.log_artifact(rid, str(d / name))
        figures = sorted((d / "figures").glob("*.png")) if (d / "figures").is_dir() else []
        for fig in figures:
            mc.log_artifact(rid, str(fig), artifact_path="figures")
    except BaseException:
        mc.set_terminated(rid, status="FAILED")
        raise
    mc.set_terminated(rid, status="FINISHED")
    return rid


def log_sweep(sweep_dir: os.PathLike, experiment: str, *, tracking_uri: str | None = None) -> list[str]:
    """Log every finished job under a sweep directory as a run of one MLflow experiment (jobs logged
    before are skipped); the experiment is tagged with the sweep directory.

    Returns:
      the MLflow run ids logged now.
    """
    from acslwl_jax.output import aggregate

    root = pathlib.Path(sweep_dir)
    finished, _ = aggregate.find_jobs(root)
    mc = client(tracking_uri)
    experiment_id(mc, experiment, tags={"acslwl.sweep_dir": str(root.resolve())})
    out = []
    for job in finished:
        rid = log_run(job, experiment, mlflow_client=mc, job=job.relative_to(root).as_posix() or ".")
        if rid is not None:
            out.append(rid)
    return out


def sweep_experiment_name(study: str, sweep_dir: os.PathLike) -> str:
    """The MLflow experiment of a sweep: ``<experiment.name>/<sweep directory's name>`` (the timestamp
    of ``multirun/<name>/<timestamp>``)."""
    return f"{study}/{pathlib.Path(sweep_dir).name}"
