"""Hydra callbacks of ``acslwl-run``: launcher environment before a sweep, aggregation after it.

Registered in ``conf/config.yaml`` as ``hydra.callbacks.sweep``; Hydra instantiates it in the
launching process of every run and pickles it to the launcher's workers.

* ``on_run_start`` (a single run, before Hydra creates its directory): validates the configuration
  and the memory estimate (:mod:`acslwl_jax.preflight`); a bad value exits 2 with one line and
  leaves no directory behind.

* ``on_multirun_start`` (before any job is launched, in the launching process, whose environment
  the joblib/loky workers inherit): refuses (exit 2) a sweep whose ``output.dir`` (the sweep's
  directory: ``hydra.sweep.dir`` defaults to it) and ``hydra.sweep.dir`` disagree, and a sweep in
  which several jobs would share one directory (their overrides differ only in keys that
  ``hydra.job.override_dirname`` leaves out,
  such as ``experiment.seed``: the later jobs would be skipped as finished); sets
  ``XLA_PYTHON_CLIENT_PREALLOCATE=false`` (several jobs may share one GPU) and, for the joblib
  launcher, caps the BLAS/OpenMP thread pools of each worker at ``cpus // n_jobs``
  (``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS``, ...). A variable that is
  already set is left alone. XLA's own CPU thread pool has no such switch (docs/sweeps.md).
* ``on_multirun_end`` (after the last job): :func:`acslwl_jax.api.write_aggregate` on
  ``hydra.sweep.dir``, printing the table. Hydra wraps callbacks in ``except Exception`` and turns
  an exception into a one-line *warning* with exit status 0, so a failure here is reported by this
  callback itself: an ``acslwl-run: error: ...`` message on stderr, then ``SystemExit(2)`` (which
  Hydra does not catch) when ``strict`` — the sweep command exits 2 although every job finished.
"""

from __future__ import annotations

import os
import pathlib
import sys
import time
from typing import Any

from hydra.experimental.callback import Callback

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
# Set by on_multirun_start for the jobs (same process, or the launcher's workers, which inherit it):
SWEEP_JOBS_ENV = "ACSLWL_SWEEP_JOBS"  # how many jobs the sweep has (when known)
SWEEP_START_ENV = "ACSLWL_SWEEP_START"  # time.time() when the sweep started


def parallel_jobs(n_jobs: Any, cpus: int) -> int:
    """How many jobs joblib runs at once for ``n_jobs`` (joblib's rule: -1 = all CPUs, -2 = all
    but one, ...; None = 1)."""
    if n_jobs is None:
        return 1
    n = int(n_jobs)
    if n < 0:
        n = cpus + 1 + n
    return max(1, n)


def colliding_job_dirs(config) -> dict[str, int]:
    """Job directory names that several jobs of a basic-sweeper sweep would share.

    Only with a ``hydra.sweep.subdir`` from ``hydra.job.override_dirname``
    (:data:`acslwl_jax.output.aggregate.SUBDIRS`), whose ``exclude_keys`` (``experiment.seed``,
    ``output.*`` flags, ...) can map different jobs to one name. Returns ``{name: number of jobs}``
    for the names used more than once (empty if none, or when the sweep cannot be expanded here).
    """
    from acslwl_jax.output import aggregate

    names: dict[str, int] = {}
    for name in aggregate.sweep_job_names(config.hydra) or ():
        names[name] = names.get(name, 0) + 1
    return {k: v for k, v in names.items() if v > 1}


def sweep_size(config) -> int | None:
    """How many jobs a sweep launches: the basic sweeper's grid (``hydra.sweeper.params`` and the
    command line's sweeps); None when it cannot be known here (another sweeper)."""
    try:
        hydra_cfg = config.hydra
        target = str(hydra_cfg.sweeper.get("_target_", ""))
        if not target.endswith("BasicSweeper"):
            return None
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        params = [f"{k}={v}" for k, v in (hydra_cfg.sweeper.get("params") or {}).items()]
        params += list(hydra_cfg.overrides.task)
        parser = OverridesParser.create()
        return len(BasicSweeper.split_arguments(parser.parse_overrides(params), None)[0])
    except Exception:  # noqa: BLE001 - a count that cannot be made only loses the "of N"
        return None


def _duration(seconds: float) -> str:
    m, s = divmod(int(round(max(seconds, 0.0))), 60)
    return f"{m // 60} h {m % 60:02d} min" if m >= 60 else f"{m} min {s:02d} s"


def sweep_line(k: int, n: int | None, name: str, finished: int, finished_now: int, elapsed: float) -> str:
    """``job k of N (name): F finished, elapsed T, ETA E``. The ETA is the jobs left (N - F) at the rate
    the sweep has finished jobs since it started (``finished_now`` in ``elapsed`` seconds, parallel
    workers included); none before the first job of this sweep finished."""
    text = f"acslwl-run: job {k}" + (f" of {n}" if n else "") + (f" ({name})" if name else "")
    text += f": {finished} finished, elapsed {_duration(elapsed)}"
    if n and finished_now > 0:
        text += f", ETA {_duration(elapsed / finished_now * max(n - finished, 0))}"
    return text


class SweepCallback(Callback):
    """Launcher environment before a sweep and aggregation of its directory after it.

    Args:
      aggregate: run the aggregation on ``hydra.sweep.dir`` when the sweep ends.
      figures: let the aggregation draw ``figures/detection_rate_vs_<column>.png``.
      strict: exit with status 2 when the aggregation fails (else: the error message only).
      limit_threads: cap each joblib worker's BLAS/OpenMP threads at ``cpus // n_jobs``.
    """

    def __init__(self, aggregate: bool = True, figures: bool = True, strict: bool = True,
                 limit_threads: bool = True) -> None:
        self.aggregate = bool(aggregate)
        self.figures = bool(figures)
        self.strict = bool(strict)
        self.limit_threads = bool(limit_threads)

    def on_run_start(self, config, **kwargs: Any) -> None:
        """A single run: validate the configuration (and that it fits the machine's memory) before
        Hydra creates the run directory, so a bad value leaves no directory behind."""
        from omegaconf import OmegaConf

        from acslwl_jax import preflight
        from acslwl_jax.config import ConfigError, load_config

        try:
            task = OmegaConf.masked_copy(config, [k for k in config if k != "hydra"])
            preflight.check_memory(load_config(task))
        except ConfigError as err:
            from acslwl_jax.config import suggestions

            hints = suggestions(a for a in config.hydra.overrides.task if "=" in a)
            print("; ".join([f"acslwl-run: error: {err}", *hints]), file=sys.stderr, flush=True)
            raise SystemExit(2) from None
        except Exception:  # noqa: BLE001 - anything else is reported by the job itself, as before
            return

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        from acslwl_jax.config import ConfigError, check_name

        try:  # experiment.name is a component of the sweep's directory (multirun/<name>/<time>)
            name = (config.get("experiment") or {}).get("name")
            if name is not None:
                check_name("experiment.name", name)
        except ConfigError as err:
            print(f"acslwl-run: error: {err}", file=sys.stderr, flush=True)
            raise SystemExit(2) from None
        out_dir = (config.get("output") or {}).get("dir")
        sweep_dir = str(config.hydra.sweep.dir)
        if out_dir is not None and os.path.abspath(str(out_dir)) != os.path.abspath(sweep_dir):
            print(f"acslwl-run: error: in a sweep (-m) output.dir is the sweep's directory, but "
                  f"hydra.sweep.dir={sweep_dir} names another one; set only one of them",
                  file=sys.stderr, flush=True)
            raise SystemExit(2)
        clashes = colliding_job_dirs(config)
        if clashes:
            name, n = next(iter(clashes.items()))
            print(f"acslwl-run: error: {n} jobs of this sweep would share the directory "
                  f"{config.hydra.sweep.dir}/{name} (their overrides differ only in keys left out "
                  "of hydra.job.override_dirname, e.g. experiment.seed): the later ones would be "
                  "skipped as finished or overwrite each other. Name the key in the job "
                  "directories, e.g. "
                  "'hydra.sweep.subdir=${acslwl_dirname:${hydra.job.override_dirname}}_seed${experiment.seed}'",
                  file=sys.stderr, flush=True)
            raise SystemExit(2)
        # The sweep directory exists before any job (a sweeper may write there before the launcher).
        pathlib.Path(str(config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
        launcher = config.hydra.launcher
        target = str(launcher.get("_target_", ""))
        n_jobs = sweep_size(config)
        os.environ[SWEEP_START_ENV] = repr(time.time())
        if n_jobs is not None:
            os.environ[SWEEP_JOBS_ENV] = str(n_jobs)
        else:
            os.environ.pop(SWEEP_JOBS_ENV, None)
        if "joblib" in target.lower():
            # Several workers write to one stream: lines, not bars (acslwl_jax/progress.py).
            os.environ.setdefault("ACSLWL_PROGRESS", "lines")
            if self.limit_threads:
                cpus = os.cpu_count() or 1
                threads = max(1, cpus // parallel_jobs(launcher.get("n_jobs", -1), cpus))
                for var in THREAD_VARS:
                    os.environ.setdefault(var, str(threads))

    def on_job_start(self, config, **kwargs: Any) -> None:
        """A job of a sweep starts: one line ``job k of N (its overrides): F finished, elapsed, ETA``
        on stderr (finished jobs counted from the sweep directory's ``DONE`` markers), unless
        ``output.progress=false``."""
        try:
            from hydra.core.hydra_config import HydraConfig
            from hydra.types import RunMode

            hc = HydraConfig.get()
            if hc.mode != RunMode.MULTIRUN or not (config.get("output") or {}).get("progress", True):
                return
            start = float(os.environ.get(SWEEP_START_ENV, time.time()))
            total = os.environ.get(SWEEP_JOBS_ENV)
            done = [p / "DONE" for p in pathlib.Path(str(hc.sweep.dir)).iterdir() if (p / "DONE").is_file()]
            finished_now = sum(1 for d in done if d.stat().st_mtime >= start)
            print(sweep_line(int(hc.job.num) + 1, int(total) if total else None, str(hc.job.override_dirname),
                             len(done), finished_now, time.time() - start), file=sys.stderr, flush=True)
        except Exception:  # noqa: BLE001 - a progress line must never stop a job
            return

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        if not self.aggregate:
            return
        sweep_dir = pathlib.Path(str(config.hydra.sweep.dir))
        try:
            from acslwl_jax import api

            table = api.write_aggregate(sweep_dir, figures=self.figures)
            print(api.format_table(table), flush=True)
        except Exception as err:  # noqa: BLE001 - every failure must be reported, loudly
            print(f"acslwl-run: error: the sweep's jobs ran, but aggregating {sweep_dir} failed: "
                  f"{type(err).__name__}: {err}\n"
                  f"acslwl-run: fix the cause and run: acslwl-aggregate {sweep_dir}",
                  file=sys.stderr, flush=True)
            if self.strict:
                raise SystemExit(2) from None


class MLflowCallback(Callback):
    """``+logger=mlflow``: finished runs into an MLflow tracking store (:mod:`acslwl_jax.tracking`).

    A single run is logged when it ends (``on_run_end``), into the MLflow experiment ``experiment``
    (default ``experiment.name``); a sweep's finished jobs are logged when the sweep ends
    (``on_multirun_end``, in the launching process: one writer, whatever the launcher), as one MLflow
    experiment (default ``<experiment.name>/<sweep directory's name>``). A job logged before (same
    ``DONE`` run id) is skipped, so a resumed sweep adds only its new jobs. Without mlflow installed
    the command stops at once with one line (exit 2), before any job runs.

    Args:
      tracking_uri: where the runs go; None: ``MLFLOW_TRACKING_URI``, else MLflow's default local store.
      experiment: the MLflow experiment's name (None: see above).
      strict: exit with status 2 when logging fails (the run directories are complete either way).
    """

    def __init__(self, tracking_uri: str | None = None, experiment: str | None = None, strict: bool = True) -> None:
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.strict = bool(strict)

    def _require(self) -> None:
        from acslwl_jax import tracking

        if not tracking.available():
            print(f"acslwl-run: error: +logger=mlflow needs the mlflow package: {tracking.INSTALL_HINT}",
                  file=sys.stderr, flush=True)
            raise SystemExit(2)

    def _report(self, what: str, err: BaseException) -> None:
        print(f"acslwl-run: error: the runs are written, but logging {what} to MLflow failed: "
              f"{type(err).__name__}: {err}", file=sys.stderr, flush=True)
        if self.strict:
            raise SystemExit(2) from None

    def on_run_start(self, config, **kwargs: Any) -> None:
        self._require()

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        self._require()

    def on_run_end(self, config, job_return=None, **kwargs: Any) -> None:
        from acslwl_jax import tracking

        hydra_cfg = getattr(job_return, "hydra_cfg", None)
        run_dir = None
        if hydra_cfg is not None:
            run_dir = pathlib.Path(str(hydra_cfg.hydra.runtime.output_dir))
        if run_dir is None or not (run_dir / "DONE").is_file():
            return
        name = self.experiment or str((config.get("experiment") or {}).get("name") or "default")
        try:
            rid = tracking.log_run(run_dir, name, tracking_uri=self.tracking_uri)
        except Exception as err:  # noqa: BLE001 - reported loudly, the run itself is safe
            self._report(str(run_dir), err)
            return
        if rid is not None:
            print(f"acslwl-run: MLflow: run {rid} in experiment {name!r} (browse: mlflow ui)", flush=True)

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        from acslwl_jax import tracking

        sweep_dir = pathlib.Path(str(config.hydra.sweep.dir))
        study = str((config.get("experiment") or {}).get("name") or "default")
        name = self.experiment or tracking.sweep_experiment_name(study, sweep_dir)
        try:
            ids = tracking.log_sweep(sweep_dir, name, tracking_uri=self.tracking_uri)
        except Exception as err:  # noqa: BLE001
            self._report(str(sweep_dir), err)
            return
        print(f"acslwl-run: MLflow: {len(ids)} run(s) logged in experiment {name!r} (browse: mlflow ui)",
              flush=True)
