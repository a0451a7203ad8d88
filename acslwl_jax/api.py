"""The public Python API: one run in memory, its run directory on disk, a sweep as one table.

::

    import acslwl_jax as ax

    r = ax.run(overrides=["+sweep=tiny", "experiment.n_seeds=8"])   # same strings as acslwl-run
    r.seeds, r.steps, r.summary, r.cpts, r.phase1, r.info            # tables, dicts, arrays
    r.save("runs/tiny")                                               # the files acslwl-run writes
    ax.load_run("runs/tiny")                                          # back as a RunResult
    ax.load_sweep("multirun/alpha/<timestamp>")                       # every job's seeds + config
    ax.compare("runs/a", "runs/b")                                    # differences, intervals, tests

:func:`run` is what ``acslwl-run`` does minus the files: the CLI calls it with the configuration
Hydra composed, then :meth:`RunResult.save`. Overrides given to :func:`run` are composed with Hydra's
compose API from the same embedded ``conf/`` (``+variant=NAME`` and ``+sweep=tiny`` group selections
included) and validated by the same :func:`~acslwl_jax.config.load_config`, so ``acslwl-run k=v`` and
``run(overrides=["k=v"])`` give identical tables. The initial DDN (``agent.initial_ddn``: paper |
file | learned) is chosen here, in :func:`initial_ddn`, and nowhere else. Nothing here prints: progress
goes to the callable given (``progress=True``: the CLI's printer, :mod:`acslwl_jax.progress`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from importlib import metadata
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from acslwl_jax.config import Config, ConfigError, config_to_dict, load_config
from acslwl_jax.engine import compiled
from acslwl_jax.output.aggregate import AggregateError, format_table  # noqa: F401  (public here)
from acslwl_jax.output.store import DONE, RunDirError

#: The arrays of ``cpts.npz`` (and of :attr:`RunResult.cpts`).
CPT_KEYS = ("hv", "cpt_D", "cpt_HA", "cpt_BT", "cpt_TVF", "structure", "detect_epoch", "seed", "hv_visits",
            "stop_epoch")

__all__ = ["CPT_KEYS", "DONE", "AggregateError", "Discovery", "Phase1Result", "Phase1Tables", "RunError",
           "RunResult", "aggregate_sweep", "calibrate", "compare", "compare_discovery", "compare_sweep", "compose",
           "format_comparison", "format_table", "initial_ddn", "is_finished", "load_run", "load_sweep", "resolve",
           "run", "run_directory", "run_phase1", "save_run", "set_precision", "write_aggregate", "write_files"]


#: A run directory that cannot be written or read as asked (finished with another configuration, in
#: use by another run, not writable, no DONE): :class:`acslwl_jax.output.store.RunDirError`.
RunError = RunDirError


# ----------------------------------------------------------------------------------------------
# Configuration: overrides -> Config, the same way as the CLI


def compose(overrides: Sequence[str] = ()):
    """The Hydra ``DictConfig`` that ``acslwl-run OVERRIDES`` would see (embedded ``conf/``).

    Uses Hydra's compose API on the package's config module, so the override grammar, the groups
    (``+variant=clip``, ``+sweep=tiny``) and the defaults list are Hydra's own. An already
    initialised Hydra (inside a Hydra app, a notebook that used ``initialize``) is restored after.

    Raises:
      ConfigError: naming ``overrides`` when Hydra rejects an override (unknown group, bad syntax).
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from hydra.initialize import get_gh_backup, restore_gh_from_backup
    from omegaconf.errors import OmegaConfBaseException

    from acslwl_jax.config import moved_sweep, register_configs

    overrides = [str(o) for o in overrides]
    moved = moved_sweep(overrides)
    if moved:
        raise ConfigError("overrides", overrides, moved)
    register_configs()
    backup = get_gh_backup()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module="acslwl_jax.conf", version_base="1.3"):
            return hydra_compose(config_name="config", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as err:
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError("overrides", overrides, f"rejected by Hydra: {message}") from None
    finally:
        restore_gh_from_backup(backup)


def resolve(config: Any = None, overrides: Sequence[str] = ()) -> Config:
    """The validated :class:`~acslwl_jax.config.Config` of ``config`` and/or ``overrides``.

    Args:
      config: None (the embedded defaults), a :class:`Config` (validated again: a hand-built
        ``Config`` gets the same one-line :class:`ConfigError` as the CLI), a nested mapping or a
        ``DictConfig``.
      overrides: Hydra-style ``"key=value"`` strings. Without ``config`` they are composed exactly as
        the CLI does (group selections allowed); with ``config`` they are plain ``key=value``
        assignments on top of it (parsed with Hydra's override grammar; no group selections).
    """
    if isinstance(overrides, str):
        overrides = [overrides]
    if config is None:
        return load_config(compose(overrides))
    if not overrides:
        return load_config(config)
    from hydra.core.override_parser.overrides_parser import OverridesParser

    flat: dict[str, Any] = {}
    for ov in OverridesParser.create().parse_overrides(list(overrides)):
        key = ov.key_or_group
        if ov.is_delete() or "." not in key or "/" in key or ov.is_sweep_override():
            raise ConfigError("overrides", ov.input_line,
                              "with a config only plain key=value assignments are allowed")
        flat[key] = ov.value()
    return load_config(config, overrides=flat)


def set_precision(cfg: Config) -> None:
    """Enable float64 when asked (must happen before any array is created), and turn on JAX's
    persistent compilation cache (``ACSLWL_CACHE_DIR``, default ``~/.cache/acslwl-jax/xla``;
    ``ACSLWL_CACHE_DIR=off`` disables it), so the jobs of a sweep compile each shape once."""
    import jax

    jax.config.update("jax_enable_x64", cfg.experiment.precision == "float64")
    cache = os.environ.get("ACSLWL_CACHE_DIR", str(pathlib.Path.home() / ".cache" / "acslwl-jax" / "xla"))
    if cache != "off" and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache)
        # Every jitted function that takes over 0.1 s to compile (the epoch, the prior's tables, the
        # initial carries), so a warm process compiles none of them.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)


# ----------------------------------------------------------------------------------------------
# Results


class Phase1Tables(NamedTuple):
    """Phase 1's tables in a :class:`RunResult` (``phase1_edges.parquet``, ``phase1.json``)."""

    edges: pd.DataFrame  # one row per (seed, learned edge), acslwl_jax.output.phase1.EDGE_COLUMNS
    report: dict  # JSON-able summary over seeds


class Phase1Result(NamedTuple):
    """What :func:`run_phase1` returns: the learned DDNs, the tables and the raw per-seed arrays."""

    priors: Any  # DDN with leading seed axis n_seeds
    edges: pd.DataFrame
    report: dict
    raw: Any  # acslwl_jax.model.discovery.SeedDiscovery of NumPy arrays


@dataclasses.dataclass
class RunResult:
    """One run in memory: what ``acslwl-run`` writes into a run directory, as Python objects.

    Attributes:
      config: the validated :class:`~acslwl_jax.config.Config`.
      seeds: one row per (seed, epoch), columns ``acslwl_jax.output.tables.SEED_COLUMNS``.
      steps: every step of the first ``output.trace_seeds`` seeds, ``tables.STEP_COLUMNS``.
      summary: ``summary.json`` (rates with Wilson intervals, behaviour before/after).
      cpts: the final models, the arrays of ``cpts.npz`` (:data:`CPT_KEYS`), leading axis n_seeds.
      phase1: :class:`Phase1Tables` with ``agent.initial_ddn=learned``, else None.
      info: ``run.json``: resolved config, overrides, versions, git revision, devices, timings.
      control: the no-fence control's rows (``control.parquet``; ``experiment.control=no_fence``),
        else None.

    :attr:`claims` gives the claims' verdicts as a DataFrame (:meth:`claims_at` those at the first or last
    epoch), :meth:`cpt` an array of ``cpts`` with named
    axes (xarray), :attr:`arena` and :attr:`detect_threshold` what the figures need.
    """

    config: Config
    seeds: pd.DataFrame
    steps: pd.DataFrame
    summary: dict
    cpts: dict
    phase1: Phase1Tables | None
    info: dict
    control: pd.DataFrame | None = None

    def save(self, directory: os.PathLike, overwrite: bool = False) -> pathlib.Path:
        """Write the run directory (see :func:`save_run`); returns its path."""
        return save_run(self, directory, overwrite=overwrite)

    @property
    def arena(self):
        """The run's world as the trajectory figures draw it (:class:`acslwl_jax.output.plots.Arena`)."""
        from acslwl_jax import params

        return params.arena(self.config)

    @property
    def detect_threshold(self) -> float:
        """The IP_HV threshold of a latent event the run used (``surprise.detect_threshold``, or
        1 - alpha/2 where it is null)."""
        from acslwl_jax.config import detect_threshold

        return detect_threshold(self.config.surprise)

    @property
    def claims(self) -> pd.DataFrame:
        """The paper's claims as this run scores them (``summary["claims"]``, SPEC §7): one row per claim,
        columns ``id, name, verdict, statistic, lo, hi, n, measure`` (and ``after`` where the summary
        says which model "after" is). Empty for a run without claims."""
        from acslwl_jax.output import claims as claims_lib

        return self.claims_at(claims_lib.FINAL)

    def claims_at(self, after: str = "final") -> pd.DataFrame:
        """The claims with *after* = ``"final"`` (:attr:`claims`, ``summary["claims"]``), ``"first"`` (the
        first epoch with the HV, ``summary["claims_first"]``) or ``"last"`` (every seed's last epoch,
        ``summary["claims_last"]``), as :attr:`claims`' table.

        Raises:
          ValueError: another ``after``.
        """
        from acslwl_jax.output import claims as claims_lib

        if after not in claims_lib.SUMMARY_KEYS:
            raise ValueError(f"after must be one of {', '.join(claims_lib.AFTER)}, got {after!r}")
        records = self.summary.get(claims_lib.SUMMARY_KEYS[after]) or []
        df = claims_lib.table(records)
        for extra in ("after",):
            if any(extra in r for r in records):
                df[extra] = [r.get(extra) for r in records]
        return df

    def cpt(self, name: str):
        """One array of :attr:`cpts` as an ``xarray.DataArray`` with named axes (``cpt("hv")`` has dims
        ``(seed, D, HA, BT, TVF)``, ``cpt("cpt_BT")`` ``(seed, BT_next, BT, SF, SA, HV)``; every name and
        meaning: :data:`acslwl_jax.output.schema.CPT_DOCS`, docs/outputs.md). Coordinates: ``seed`` the
        global seed indices, ``variable`` the observation names, ``HV_value`` the values k = 1..K-1
        (``hv_values``, ``em.hv_card=3``), other axes their category indices.

        Raises:
          KeyError: ``name`` is not an array of the run (the message lists them).
        """
        import xarray as xr

        from acslwl_jax.output.schema import CPT_DOCS
        from acslwl_jax.vocab import OBS_NAMES

        if name not in self.cpts or name not in CPT_DOCS:
            import difflib

            known = [k for k in CPT_DOCS if k in self.cpts]
            lower = {k.lower(): k for k in known}
            close = [lower[c] for c in difflib.get_close_matches(str(name).lower(), list(lower), n=1)]
            raise KeyError(f"no array {name!r} in this run's cpts" + (f"; did you mean {close[0]!r}?" if close else "")
                           + f" (arrays: {', '.join(known)})")
        dims, desc = CPT_DOCS[name]
        values = np.asarray(self.cpts[name])
        coords: dict[str, Any] = {}
        if "seed" in self.cpts and len(self.cpts["seed"]) == values.shape[0]:
            coords["seed"] = np.asarray(self.cpts["seed"])
        for axis, dim in enumerate(dims[1:], start=1):
            start = 1 if dim == "HV_value" else 0  # hv_values holds P(HV = k) for k = 1..K-1
            coords[dim] = list(OBS_NAMES) if dim == "variable" else np.arange(start, start + values.shape[axis])
        return xr.DataArray(values, dims=dims, coords=coords, name=name, attrs={"description": desc})


# ----------------------------------------------------------------------------------------------
# Running


def run_phase1(config: Any = None, overrides: Sequence[str] = (), *, progress: Any = None) -> Phase1Result:
    """Phase 1 (causal discovery, SPEC §6.1) for ``experiment.n_seeds`` seeds of a configuration.

    Args:
      progress: as in :func:`run` (True: a bar on stderr).

    Returns:
      :class:`Phase1Result`: ``priors`` (DDN, cpts float[n_seeds, |X|, |X|, 5, 11, 2]), ``edges``
      (DataFrame), ``report`` (dict), ``raw`` (SeedDiscovery of NumPy arrays).
    """
    cfg = resolve(config, overrides)
    set_precision(cfg)
    compiled.release_if_near_map_limit()
    return _phase1(cfg, _printer(progress))


def _printer(progress: Any):
    """``progress`` as :func:`run` takes it: True -> a :class:`acslwl_jax.progress.Progress` on stderr,
    False/None -> None, anything else as given."""
    if progress is True:
        from acslwl_jax.progress import Progress

        return Progress()
    return None if progress is False else progress


def _stage(progress: Any, name: str, total: int, unit: str, start: str) -> Callable | None:
    """The callable that reports one stage: a :class:`~acslwl_jax.progress.Progress` (or any object
    with a ``stage`` method) gets a stage of its own; a plain callable gets phase 2's events only, as
    ``progress(done, total, text)``."""
    if progress is None:
        return None
    if hasattr(progress, "stage"):
        return progress.stage(name, total, unit, start)
    return progress if name == "phase 2" else None


def _end(stage: Callable | None, progress: Any) -> None:
    if stage is not None and hasattr(progress, "stage"):
        stage(None, None, None)


def _phase1(cfg: Config, progress: Any = None) -> Phase1Result:
    from acslwl_jax import params
    from acslwl_jax.engine import phase1 as phase1_engine
    from acslwl_jax.output import phase1 as phase1_out

    n = cfg.experiment.n_seeds
    stage = _stage(progress, "phase 1", n, "seed", f"phase 1: causal discovery, {n:,} seeds x "
                   f"{cfg.phase1.steps:,} random steps without the fence (the first chunk compiles)")
    try:
        learned = phase1_engine.run_phase1(params.phase1_static(cfg), params.phase1_hyper(cfg), params.batch(cfg),
                                           progress=stage)
    finally:
        _end(stage, progress)
    report = phase1_out.report(learned.raw, params.phase1_settings(cfg), params.paper_prior(cfg))
    edges = phase1_out.edges_table(learned.raw, cfg.experiment.seed_start)
    return Phase1Result(learned.priors, edges, report, learned.raw)


def initial_ddn(cfg: Config, progress: Any = None):
    """The initial DDN of phase 2 (``agent.initial_ddn``), chosen in this one place.

    * ``paper``: the appendix DDN with ``agent.p``, shared by every seed;
    * ``file``: the CPTs of ``agent.cpt_file`` (:func:`acslwl_jax.params.load_prior_file`), shared;
    * ``learned``: phase 1 per seed (:func:`run_phase1`).

    Returns:
      ``(prior, priors_per_seed, phase1)``: exactly one of ``prior`` / ``priors_per_seed`` is set;
      ``phase1`` is the :class:`Phase1Result` for ``learned`` (else None). ``progress`` reports
      phase 1 (see :func:`run`).
    """
    from acslwl_jax import params
    from acslwl_jax.model import ddn as ddn_lib

    kind = cfg.agent.initial_ddn
    # The HV's slots: em.hv_card values (2 leaves every prior as it is), or with em.max_hidden = 2 the
    # joint layout of two binary HVs (ddn.TWO_HV_CARD).
    k = cfg.em.hv_card if cfg.em.max_hidden == 1 else ddn_lib.TWO_HV_CARD
    if kind == "paper":
        return ddn_lib.with_hv_card(params.paper_prior(cfg), k), None, None
    if kind == "file":
        return ddn_lib.with_hv_card(params.load_prior_file(cfg.agent.cpt_file), k), None, None
    if kind == "learned":
        learned = _phase1(cfg, progress)
        return None, ddn_lib.with_hv_card(learned.priors, k), learned
    raise ConfigError("agent.initial_ddn", kind, "must be one of paper, learned, file")  # pragma: no cover


def calibrate(cfg: Config, prior, phase_params):
    """Calibrated detection thresholds (``surprise.calibration=model_world``) applied to phase 2's
    parameters, from the model world under the initial DDN ``prior``
    (:func:`acslwl_jax.engine.calibration.calibrate_thresholds`; keys from ``experiment.seed +
    CALIBRATION_SALT``).

    Returns:
      ``(phase_params, calibration)``: unchanged parameters and None when calibration is off.
    """
    if cfg.surprise.calibration != "model_world":
        return phase_params, None
    from acslwl_jax.engine import calibration
    from acslwl_jax.engine.worlds import model_world

    rp = phase_params.rollout
    policy = None
    if cfg.agent.horizon > 1:  # the agent's own policy table (MEU otherwise)
        import jax

        from acslwl_jax.model import planning

        policy = jax.jit(planning.policy_of, static_argnums=(1, 2))(prior, rp.utility, cfg.agent.horizon,
                                                                    phase_params.gamma)
    calib = calibration.calibrate_thresholds(prior, rp, model_world.start_observation(rp.env), cfg.experiment.t_max,
                                             cfg.surprise.calibration_seeds,
                                             cfg.experiment.seed + calibration.CALIBRATION_SALT, policy)
    return phase_params._replace(rollout=calibration.apply(rp, calib)), calib


def run(config: Any = None, overrides: Sequence[str] = (), *, progress: Any = None) -> RunResult:
    """Run one configuration: validation, the initial DDN, phase 1 (if learned) and phase 2.

    Writes nothing, and prints nothing unless ``progress=True`` (see :meth:`RunResult.save`).

    Args:
      config: None (the embedded defaults), a :class:`Config`, a mapping or a ``DictConfig``;
        validated with the CLI's :func:`~acslwl_jax.config.load_config` in every case.
      overrides: ``"key=value"`` strings as on the ``acslwl-run`` command line (see :func:`resolve`).
      progress: ``True`` for what ``acslwl-run`` shows on stderr (a line per stage and while
        compiling, a bar per stage in seeds / seed-epochs, the rate at the end:
        :class:`acslwl_jax.progress.Progress`, also accepted itself); or a callable
        ``progress(done, total, text)`` called after every jitted epoch call of phase 2 (``done == 0``
        or a text starting with "compiling": a status event); None or False: nothing.

    Returns:
      the :class:`RunResult`.

    Raises:
      ConfigError: an invalid value (one line naming the key and the allowed range), before anything
        is compiled.
    """
    if isinstance(overrides, str):
        overrides = [overrides]
    cfg = resolve(config, overrides)
    return _run(cfg, list(overrides), progress)


def _run(cfg: Config, overrides: list[str], progress: Any, stream_dir: pathlib.Path | None = None
         ) -> RunResult:
    """Phases 1 and 2 of a validated configuration. With ``stream_dir`` phase 2 streams each chunk's
    rows and CPTs into that directory (:func:`acslwl_jax.output.stream.run_streaming`: memory grows
    with ``experiment.chunk_size``, not with ``n_seeds``) and the result holds no tables (None)."""
    set_precision(cfg)
    # Before this run compiles: a long-lived process (an in-process sweep, a notebook) drops the
    # executables of earlier runs once it nears the kernel's limit on memory maps (engine/compiled.py).
    compiled.release_if_near_map_limit()
    import jax

    from acslwl_jax import params
    from acslwl_jax.engine import experiment
    from acslwl_jax.output import stream, tables

    progress = _printer(progress)
    t_start = time.perf_counter()
    # The checkout that runs: read before the (possibly hours-long) run, not after it.
    revision, dirty = _git_revision(), _git_dirty()
    # a bad agent.cpt_file fails here, before compiling
    prior, priors, learned = initial_ddn(cfg, progress)
    phase1_s = time.perf_counter() - t_start if learned is not None else 0.0
    static, phase_params, spec = params.phase2_inputs(cfg)
    if cfg.surprise.calibration != "none" and hasattr(progress, "line"):
        progress.line(f"calibrating the detection thresholds in the model world "
                      f"({cfg.surprise.calibration_seeds:,} seeds, one epoch each) ...")
    phase_params, calib = calibrate(cfg, prior, phase_params)
    control_params = params.control_params(cfg, phase_params)
    n, epochs = cfg.experiment.n_seeds, cfg.experiment.max_epochs
    with_control = " (+ the no-fence control's epoch 0)" if control_params is not None else ""
    world = None  # a model-world run is scored against its known truth (output/recovery.py)
    if cfg.env.kind == "model_world":
        from acslwl_jax.output import recovery

        world = recovery.from_world(phase_params.world, cfg.surprise.alpha)

    def phase2(sink=None):
        stage = _stage(progress, "phase 2", n * epochs, "seed-epoch",
                       f"phase 2: {n:,} seeds x up to {epochs} epochs of {cfg.experiment.t_max} steps{with_control}; "
                       "the first call compiles (or loads the compilation cache)")
        try:
            return experiment.run_phase2(static, phase_params, spec, prior=prior, priors_per_seed=priors,
                                         progress=stage, sink=sink, control_params=control_params)
        finally:
            _end(stage, progress)

    seeds = steps = cpts = control = None
    if stream_dir is None:
        batch = phase2()
        seeds = tables.seeds_table(batch)
        steps = tables.steps_table(batch)
        cpts = stream.cpt_arrays(batch)
        structure = cpts["structure"]
        control = tables.control_table(batch) if batch.control is not None else None
        hv_error = None
        if world is not None:
            from acslwl_jax.output import recovery

            hv_error = recovery.hv_table_error(cpts["hv"], cpts["hv_visits"], world.hv)
        summary = tables.summarise_run(seeds, cpts["hv"], stream.claims_bt(cpts), structure, cpts["hv_visits"], control,
                                       world=world, hv_error=hv_error, hv_card=stream.claims_hv_card(cpts),
                                       structure2=cpts.get("structure2"))
    else:
        from acslwl_jax.output import stream

        batch, summary = stream.run_streaming(phase2, stream_dir, world=world)
    wall = time.perf_counter() - t_start
    timings = batch.timings
    info = {
        "config": config_to_dict(cfg), "overrides": list(overrides), "versions": _versions(),
        "git_revision": revision, "git_dirty": dirty, "devices": [str(d) for d in jax.devices()],
        "argv": list(sys.argv), "wall_time_s": wall, "phase2_wall_s": timings.wall_s,
        "first_call_s": timings.first_call_s, "phase1_wall_s": phase1_s,
        "n_chunks": timings.n_chunks, "chunk_size": timings.chunk_size,
        # Simulated seed-steps (padding lanes and masked steps included) per second of phase 2,
        # the first call's compile included.
        "seed_steps_per_s": timings.simulated_seed_steps / max(timings.wall_s, 1e-9),
        "calibration": None if calib is None else calib.as_dict(),
    }
    phase1 = None
    if learned is not None:
        report = _json_native(learned.report)
        info["phase1"] = report
        phase1 = Phase1Tables(learned.edges, report)
    return RunResult(cfg, seeds, steps, _json_native(summary), cpts, phase1, _json_native(info), control)


def _json_native(obj):
    """``obj`` as it reads back from JSON (tuples -> lists, NaN -> None), so that
    ``load_run(save(r))`` gives back equal dicts."""
    from acslwl_jax.output import store

    return json.loads(json.dumps(store._jsonable(obj), allow_nan=False))


def _versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("acslwl-jax", "jax", "jaxlib", "numpy", "optax", "chex", "hydra-core", "pandas"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _git_revision() -> str | None:
    try:
        here = pathlib.Path(__file__).resolve().parent
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=5)
        return rev.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _git_dirty(here: os.PathLike | None = None) -> bool | None:
    """Whether the checkout of ``here`` (default: this package) has uncommitted changes to tracked
    files (``git status --porcelain --untracked-files=no``): then ``git_revision`` alone does not say
    which code ran. None outside a git checkout."""
    here = pathlib.Path(__file__).resolve().parent if here is None else pathlib.Path(here)
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return None if out.returncode != 0 else bool(out.stdout.strip())


# ----------------------------------------------------------------------------------------------
# Run directories


def is_finished(directory: os.PathLike) -> bool:
    """True when ``directory`` holds a finished run (its ``DONE`` exists)."""
    return (pathlib.Path(directory) / DONE).exists()


def write_files(result: RunResult, directory: os.PathLike) -> None:
    """Every file of a run into ``directory`` (a staging directory of the run-directory protocol),
    each atomically (``acslwl_jax.output.store``), ``DONE`` not included.

    Files: ``phase1_edges.parquet`` and ``phase1.json`` (learned initial DDN), ``seeds.parquet``,
    ``steps.parquet``, ``cpts.npz`` (unless streamed there already: ``result.seeds is None``),
    ``control.parquet`` (the no-fence control, when the run has one),
    ``summary.json``, ``run.json``, ``figures/*.png`` (with ``output.figures``: the learning curve, the
    claims panel, trajectories and surprise traces, :func:`acslwl_jax.output.plots.run_figures`).
    """
    from acslwl_jax.output import store, stream

    out = pathlib.Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    if result.phase1 is not None:
        store.write_parquet(result.phase1.edges, out / "phase1_edges.parquet")
        store.write_json(result.phase1.report, out / "phase1.json")
    seeds, steps = result.seeds, result.steps
    if seeds is not None:
        store.write_parquet(seeds, out / "seeds.parquet", table="seeds")
        store.write_parquet(steps, out / "steps.parquet", table="steps")
        keys = (*CPT_KEYS, *stream.CPT_KEYS_K, *stream.CPT_KEYS_TWO)  # em.hv_card > 2 / em.max_hidden = 2 only
        store.write_npz(out / "cpts.npz", **{k: result.cpts[k] for k in keys if k in result.cpts})
        if result.control is not None:
            store.write_parquet(result.control, out / "control.parquet", table="seeds")
    store.write_json(result.summary, out / "summary.json")
    store.write_json(result.info, out / "run.json")
    if result.config.output.figures:
        from acslwl_jax import params
        from acslwl_jax.output import plots

        if seeds is None:  # streamed: the tables are on disk only
            seeds, steps = pd.read_parquet(out / "seeds.parquet"), pd.read_parquet(out / "steps.parquet")
        plots.run_figures(out, seeds, steps, params.arena(result.config), params.detect_threshold(result.config),
                          summary=result.summary)


def save_run(result: RunResult, directory: os.PathLike, overwrite: bool = False) -> pathlib.Path:
    """Write a run directory through the run-directory protocol (:func:`acslwl_jax.output.store.
    save_directory`: an exclusive lock, the files written into a staging directory by
    :func:`write_files`, then moved into place with ``DONE`` last, holding the configuration hash).

    Raises:
      RunError: ``directory`` holds a finished run and ``overwrite`` is False; it is in use by
        another run; it is not writable.
    """
    from acslwl_jax.output import store

    out = pathlib.Path(directory)
    store.save_directory(out, result.info["config"], lambda staging: write_files(result, staging),
                         overwrite=overwrite, extra={"n_seeds": result.summary["n_seeds"]})
    return out


def run_directory(cfg: Config, directory: os.PathLike, overrides: Sequence[str] = (), *,
                  progress: Any = None, hydra_files: Mapping[str, str] | None = None,
                  edge_files: Sequence[str] = ()):
    """One ``acslwl-run`` job: :func:`run` into a run directory under its protocol (one owner, staged
    files, ``DONE`` last, a resume checked against the configuration hash and the manifest), with the
    ownership, memory, input-file, disk and writability checks before anything is traced
    (:mod:`acslwl_jax.preflight`). With ``experiment.chunk_size > 0`` phase 2 streams its rows and
    CPT shards (``cpts/part-*.npz``) to disk chunk by chunk. Prints nothing.

    Args:
      cfg: a validated configuration; directory: the run directory.
      overrides: the command line's overrides (recorded in run.json).
      progress: as in :func:`run` (the CLI passes a :class:`acslwl_jax.progress.Progress`).
      hydra_files: ``{name: YAML text}`` written to ``.hydra/`` with the job's files.
      edge_files: names of files the caller's framework writes into the directory (Hydra's job log):
        allowed there, never removed (:class:`acslwl_jax.output.store.RunDirectory`).

    Returns:
      ``(summary, info)``, or None when the directory is finished with this configuration
      (``output.resume=true``: skipped).

    Raises:
      ConfigError: the run does not fit the machine's memory; a bad ``agent.cpt_file``.
      RunError: the directory holds entries this engine did not write (nothing is touched); not
        writable, no free space, in use by another run, finished with another configuration (or
        with any, under ``output.resume=false``), finished but damaged; an operating-system error
        while the job wrote (``RunWriteError``: no space left, ...; nothing committed).
    """
    from acslwl_jax import params, preflight
    from acslwl_jax.output import store

    out = pathlib.Path(directory)
    # Before anything is touched, validated or compiled: a directory holding entries this engine did
    # not write is refused (and checked again under the lock).
    store.check_owned(out, edge_files)
    preflight.check_memory(cfg)  # pure configuration checks
    if cfg.agent.initial_ddn == "file":
        params.read_prior_arrays(cfg.agent.cpt_file)  # headers, then arrays, before the directory is locked
    try:
        with store.RunDirectory(out, config_to_dict(cfg), resume=cfg.output.resume, wait=cfg.output.wait,
                                edge_files=edge_files) as rd:
            if rd.finished:
                return None
            preflight.check_disk(cfg, out)
            stream_dir = rd.staging if cfg.experiment.chunk_size > 0 else None
            result = _run(cfg, list(overrides), progress, stream_dir=stream_dir)
            write_files(result, rd.staging)
            for name, text in (hydra_files or {}).items():
                store.atomic_write_bytes(rd.staging / ".hydra" / name, text.encode())
            rd.commit({"n_seeds": result.summary["n_seeds"]})
    except OSError as err:  # ENOSPC, EIO, ...: the job's FAILED is written (best effort), no DONE
        raise store.write_error(out, err) from None
    return result.summary, result.info


def _read_file(d: pathlib.Path, name: str, read: Callable[[pathlib.Path], Any]) -> Any:
    """``read(d / name)``; a missing or unreadable file is one :class:`RunError` line naming it."""
    path = d / name
    try:
        return read(path)
    except FileNotFoundError:
        raise RunError(f"{d} holds DONE but lacks {name}: the directory is damaged") from None
    except Exception as err:  # noqa: BLE001 - any unreadable file is reported the same way
        text = str(err).splitlines()[0] if str(err) else ""
        raise RunError(f"cannot read {path}: {type(err).__name__}: {text}") from None


def load_run(directory: os.PathLike, verify: bool = True) -> RunResult:
    """A saved run directory back as a :class:`RunResult` (the config re-validated from ``run.json``).

    Args:
      directory: a finished run directory.
      verify: first check every file against ``DONE``'s manifest (sizes, then SHA-256:
        :func:`acslwl_jax.output.store.check_done`); False reads the files unchecked.

    Raises:
      RunError: the directory has no ``DONE``, is damaged (a file missing or changed since ``DONE``
        was written: one line naming it), or a file is missing or unreadable.
    """
    from acslwl_jax.output import store, stream

    d = pathlib.Path(directory)
    if not is_finished(d):
        raise RunError(f"{d} is not a finished run (no DONE)")
    if verify:
        store.check_done(d)

    def read_json(p):
        return json.loads(p.read_text())

    info = _read_file(d, "run.json", read_json)
    summary = _read_file(d, "summary.json", read_json)
    seeds = _read_file(d, "seeds.parquet", pd.read_parquet)
    steps = _read_file(d, "steps.parquet", pd.read_parquet)
    cpts_name = "cpts.npz" if (d / "cpts.npz").is_file() else stream.CPT_DIR
    # cpts.npz, or the shards cpts/part-*.npz of a streamed run
    cpts = _read_file(d, cpts_name, lambda p: stream.read_cpts(d))
    phase1 = None
    if (d / "phase1.json").is_file():
        phase1 = Phase1Tables(_read_file(d, "phase1_edges.parquet", pd.read_parquet),
                              _read_file(d, "phase1.json", read_json))
    control = _read_file(d, "control.parquet", pd.read_parquet) if (d / "control.parquet").is_file() else None
    if not isinstance(info, dict) or not isinstance(info.get("config"), dict):
        raise RunError(f"{d / 'run.json'} holds no configuration")
    return RunResult(load_config(info["config"]), seeds, steps, summary, cpts, phase1, info, control)


# ----------------------------------------------------------------------------------------------
# Sweeps


def _flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = tuple(v) if isinstance(v, list) else v
    return out


def _config_column(values: Sequence[Any], lengths: np.ndarray) -> pd.Series:
    """One configuration key's column over the jobs (``values[j]`` repeated ``lengths[j]`` times), with
    ``null`` kept as a missing value of a nullable dtype, never as NaN: bools ``boolean``, integers
    ``Int64``, numbers ``Float64`` (``pd.NA`` for null), anything else ``object`` (``None`` for null)."""
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool | np.bool_) for v in present):
        dtype = "boolean"
    elif present and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in present):
        dtype = "Int64"
    elif present and all(isinstance(v, int | float | np.number) and not isinstance(v, bool) for v in present):
        dtype = "Float64"
    else:
        dtype = object
    if dtype is object:
        arr = np.empty(int(lengths.sum()), dtype=object)
        arr[:] = [v for v, n in zip(values, lengths, strict=True) for _ in range(int(n))]
        return pd.Series(arr, dtype=object)
    job = pd.array([pd.NA if v is None else v for v in values], dtype=dtype)
    return pd.Series(job.take(np.repeat(np.arange(len(values)), lengths)), dtype=dtype)


def load_sweep(directory: os.PathLike, verify: bool = True) -> pd.DataFrame:
    """Every finished job's ``seeds`` rows under ``directory``, with the job's resolved configuration.

    The jobs are those :func:`acslwl_jax.output.aggregate.aggregate_directory` counts: with Hydra's
    ``multirun.yaml`` exactly the sweep's jobs (stray directories are left out and listed), and one
    job per configuration (a second job with the same configuration hash is left out and listed).

    Args:
      directory: a sweep directory, a directory of sweeps, or a run directory.
      verify: check every finished job against its ``DONE`` manifest first (sizes, then SHA-256);
        a damaged job is an error naming the file. False reads the files unchecked.

    Returns:
      one row per (job, seed, epoch): ``job`` (the job directory relative to ``directory``), the
      seeds columns (``tables.SEED_COLUMNS``), then one column per configuration key with its dotted
      name (``surprise.alpha``, ``env.target``, ...; lists as tuples) holding the value the job ran
      with (``run.json`` ``"config"``, defaults included). A ``null`` stays null, distinct from any
      value: numbers are ``Float64``/``Int64`` columns with ``pd.NA``, flags ``boolean``, text ``object``
      with ``None`` (group with ``dropna=False`` to keep those jobs). Every key whose null means a
      computed default also gets ``<key>_effective``, the value the job used
      (:func:`acslwl_jax.config.effective_values`: ``surprise.detect_threshold_effective`` = 1 - alpha/2
      where the threshold is null, ``experiment.control_effective``), so
      ``groupby("surprise.detect_threshold_effective")`` keeps every job. ``df.attrs["unfinished"]``
      lists the jobs without ``DONE`` (skipped), ``df.attrs["stray"]`` the finished directories
      ``multirun.yaml`` does not list, ``df.attrs["duplicates"]`` the jobs left out as a repeated
      configuration (``{"job", "same_as"}``); ``df.attrs["root"]`` is ``directory``.

    Raises:
      AggregateError: no finished job, a damaged job, or a job's files are unreadable.
    """
    from acslwl_jax.config import EFFECTIVE_SUFFIX, effective_values
    from acslwl_jax.output import aggregate as agg

    root = pathlib.Path(directory)
    if not root.is_dir():
        raise AggregateError(f"{root} is not a directory")
    jobs = agg.select_jobs(root, verify=verify)
    if not jobs.counted:
        raise AggregateError(f"no finished job (a directory holding DONE) under {root}")
    frames, configs = [], []
    for path, seeds, info in jobs.counted:
        raw = info.get("config") or {}
        config = _flatten(raw)
        try:
            effective = effective_values(load_config(raw))
        except ConfigError:  # a run.json of an older schema: its defaults cannot be resolved here
            effective = {}
        for key in effective_values(Config()):
            if key in config:
                config[key + EFFECTIVE_SUFFIX] = effective.get(key)
        frame = seeds.copy()
        frame.insert(0, "job", path.relative_to(root).as_posix() or ".")
        frames.append(frame)
        configs.append(config)
    df = pd.concat(frames, ignore_index=True)
    lengths = np.array([len(f) for f in frames])
    keys = list(dict.fromkeys(k for c in configs for k in c))
    columns = {k: _config_column([c.get(k) for c in configs], lengths) for k in keys}
    df = pd.concat([df, pd.DataFrame(columns, index=df.index)], axis=1)
    df.attrs["unfinished"] = [p.relative_to(root).as_posix() for p in jobs.unfinished]
    df.attrs["stray"] = jobs.stray
    df.attrs["duplicates"] = jobs.duplicates
    df.attrs["root"] = str(root)
    return df


def aggregate_sweep(directory: os.PathLike, verify: bool = True) -> pd.DataFrame:
    """The sweep's aggregate table, one row per (counted job, epoch): rates with Wilson intervals,
    behaviour means and claim verdicts (:func:`acslwl_jax.output.aggregate.aggregate_table`). Reads
    only: nothing is written (:func:`write_aggregate` writes the table and its figures). With
    ``verify`` (default) every job is first checked against its ``DONE`` manifest (a damaged job is an
    :class:`AggregateError` naming the file); ``verify=False`` reads the files unchecked."""
    from acslwl_jax.output import aggregate as agg

    return agg.aggregate_table(directory, verify=verify)


def write_aggregate(directory: os.PathLike, out: os.PathLike | None = None, figures: bool = True,
                    verify: bool = True) -> pd.DataFrame:
    """:func:`aggregate_sweep`, written: the table to ``out`` (default ``DIRECTORY/aggregate.parquet``)
    and, with ``figures``, the sweep's figures to ``figures/`` beside it (what ``acslwl-aggregate``
    and the end of ``acslwl-run -m`` do; :func:`acslwl_jax.output.aggregate.aggregate_directory`).
    Returns the table; ``df.attrs["out"]`` and ``df.attrs["figures"]`` name the files written."""
    from acslwl_jax.output import aggregate as agg

    return agg.aggregate_directory(directory, out=out, figures=figures, verify=verify)


# ----------------------------------------------------------------------------------------------
# Comparing configurations


def _read_tables(directory: pathlib.Path, verify: bool = True) -> tuple[pd.DataFrame, dict, pd.DataFrame | None]:
    """``seeds.parquet``, ``summary.json`` and ``control.parquet`` (or None) of a finished run, first
    checked against its ``DONE`` manifest (``verify``)."""
    from acslwl_jax.output import store

    if not is_finished(directory):
        raise RunError(f"{directory} is not a finished run (no DONE)")
    if verify:
        store.check_done(directory)
    seeds = _read_file(directory, "seeds.parquet", pd.read_parquet)
    summary = _read_file(directory, "summary.json", lambda p: json.loads(p.read_text()))
    control = directory / "control.parquet"
    return seeds, summary, _read_file(directory, "control.parquet", pd.read_parquet) if control.is_file() else None


def _sample(run: Any, label: str | None, index: int, verify: bool = True):
    """A :class:`acslwl_jax.output.compare.Sample` from a RunResult, a run directory or sweep rows."""
    from acslwl_jax.output.compare import Sample

    if isinstance(run, RunResult):
        if run.seeds is None:
            raise ValueError("a streamed RunResult holds no tables; compare its run directory instead")
        name = " ".join(run.info.get("overrides") or []) or f"run {index + 1}"
        return Sample(label or name, run.seeds, run.summary, run.control)
    if isinstance(run, pd.DataFrame):
        jobs = run["job"].unique() if "job" in run.columns else []
        if len(jobs) > 1:
            raise ValueError(f"sweep rows of {len(jobs)} jobs ({', '.join(map(str, jobs[:4]))}, ...): select "
                             "one job's rows per argument, e.g. runs[runs.job == NAME]")
        summary = control = None
        root = run.attrs.get("root")
        if root is not None and len(jobs) == 1:  # the job's own summary and control (claims, claim 0)
            d = pathlib.Path(root) / str(jobs[0])
            if (d / "summary.json").is_file():
                summary = json.loads((d / "summary.json").read_text())
            if (d / "control.parquet").is_file():
                control = pd.read_parquet(d / "control.parquet")
        name = str(jobs[0]) if len(jobs) == 1 else f"rows {index + 1}"
        return Sample(label or name, run, summary, control)
    if isinstance(run, str | os.PathLike):
        d = pathlib.Path(run)
        seeds, summary, control = _read_tables(d, verify)
        return Sample(label or str(d), seeds, summary, control)
    raise TypeError(f"cannot compare a {type(run).__name__}: give RunResults, run directories or sweep rows "
                    "(a load_sweep DataFrame of one job)")


def compare(a: Any, b: Any, *others: Any, labels: Sequence[str] | None = None,
            epochs: Sequence[int] | None = None, verify: bool = True) -> pd.DataFrame:
    """Compare configurations: every metric of ``b`` (and of each of ``others``) against the baseline ``a``.

    Per metric (detection rates, related-set shares, final structures, bumps and reach per epoch,
    learning stopped, the no-fence control, claim statistics and verdicts) the difference B - A with
    its 95 % interval and a test: two proportions by Newcombe's interval and Fisher's exact test,
    two means by Welch's interval and t test, with Holm's correction across all the table's tests
    (``p_holm``). See :mod:`acslwl_jax.output.compare`.

    Args:
      a, b, *others: each a :class:`RunResult`, a finished run directory, or sweep rows (the rows of one
        job of :func:`load_sweep`, e.g. ``runs[runs.job == "surprise.alpha=0.01"]``: its summary and
        control are read from the sweep directory for the claims).
      labels: names of the runs in the table (default: the overrides of a RunResult, the directory,
        the job).
      epochs: the epochs whose per-epoch metrics are compared (default: every epoch both have).
      verify: check a run directory against its ``DONE`` manifest before reading it (a damaged one
        is a :class:`RunError` naming the file); False reads it unchecked.

    Returns:
      one row per (comparison, metric): :data:`acslwl_jax.output.compare.COLUMNS`;
      :func:`format_comparison` prints it.
    """
    from acslwl_jax.output import compare as compare_lib

    runs = [a, b, *others]
    labels = list(labels) if labels is not None else [None] * len(runs)
    if len(labels) != len(runs):
        raise ValueError(f"{len(labels)} labels for {len(runs)} runs")
    samples = [_sample(r, lab, i, verify) for i, (r, lab) in enumerate(zip(runs, labels, strict=True))]
    return compare_lib.compare_samples(samples[0], samples[1:], epochs)


def compare_sweep(directory: os.PathLike, baseline: str | None = None, epochs: Sequence[int] | None = None,
                  verify: bool = True) -> pd.DataFrame:
    """Every finished job of a sweep against one of them (:func:`compare`, Holm's correction across all
    the sweep's comparisons).

    Args:
      directory: the sweep directory.
      baseline: the job (its directory relative to ``directory``) the others are compared with;
        default the first job in sorted order.
      epochs: as in :func:`compare`.
      verify: as in :func:`load_sweep`.
    """
    runs = load_sweep(directory, verify=verify)
    jobs = sorted(runs.job.unique())
    if len(jobs) < 2:
        raise AggregateError(f"{directory} holds {len(jobs)} finished job(s); a comparison needs two")
    base = jobs[0] if baseline is None else baseline
    if base not in jobs:
        import difflib

        close = difflib.get_close_matches(base, jobs, n=1)
        hint = f"; did you mean {close[0]}?" if close else f"; jobs: {', '.join(jobs)}"
        raise AggregateError(f"no finished job {base!r} in {directory}{hint}")
    parts = {j: runs[runs.job == j] for j in jobs}
    for frame in parts.values():
        frame.attrs["root"] = runs.attrs.get("root")
    return compare(parts[base], *(parts[j] for j in jobs if j != base), epochs=epochs)


def format_comparison(df: pd.DataFrame, significant_only: bool = False) -> str:
    """:func:`compare`'s table as text (what ``acslwl-compare`` prints; see
    :func:`acslwl_jax.output.compare.format_comparison`)."""
    from acslwl_jax.output import compare as compare_lib

    return compare_lib.format_comparison(df, significant_only)


# ----------------------------------------------------------------------------------------------
# Established latent-variable discovery on the same trajectories


class Discovery(NamedTuple):
    """:func:`compare_discovery`'s answer: ``per_seed`` (one row per seed, the method's and ACSLWL's
    verdicts, :func:`acslwl_jax.output.established.discovery_table`) and ``summary`` (rates with Wilson
    95 % intervals and the runtime, :func:`acslwl_jax.output.established.summary`); ``str()`` prints the
    summary as a table."""

    per_seed: pd.DataFrame
    summary: pd.DataFrame

    def __str__(self) -> str:
        from acslwl_jax.output import established

        return established.format_summary(self.summary)


def compare_discovery(run: Any, method: str = "fci", *, alpha: float = 0.05, test: str = "chisq",
                      tiers: bool = True, nodes: Sequence[str] | None = None, seeds: Sequence[int] | None = None,
                      tau_max: int = 1, verify: bool = True, progress: Callable | None = None) -> Discovery:
    """An established latent-variable discovery method on each traced seed's phase-2 transitions,
    beside ACSLWL's verdict on the same seeds (the ``[compare]`` extra: causal-learn, tigramite).

    Per seed, its executed transitions ``(x_t, a_t, x_{t+1})`` pooled over its epochs; the method asks
    whether BT and D at t+1 share a latent cause (FCI: the PAG edge ``BT' <-> D'``; LPCMCI: the
    contemporaneous ``BT <-> D``). See :mod:`acslwl_jax.output.established` and docs/model-choices.md
    "FCI's latent mark".

    Args:
      run: a :class:`RunResult` or a finished run directory whose ``steps.parquet`` traces the seeds
        (``output.trace_seeds`` >= the seeds compared).
      method: ``"fci"`` (causal-learn) or ``"lpcmci"`` (tigramite).
      alpha: the CI tests' level (default 0.05, the paper's surprise.alpha).
      test: FCI's CI test, ``"chisq"`` or ``"gsq"``.
      tiers: FCI with the temporal tiers x_t < a_t < x_{t+1} as background knowledge.
      nodes: FCI's variables (default all ten, :data:`acslwl_jax.output.established.NODES`;
        ``established.FOCUSED``: D, BT, SF, SA, D', BT').
      seeds: the global seed indices to compare (default every traced seed).
      tau_max: LPCMCI's largest lag.
      verify: check a run directory against its ``DONE`` manifest first.
      progress: called as ``progress(done, total)`` after each seed.

    Returns:
      a :class:`Discovery` ``(per_seed, summary)``.

    Raises:
      acslwl_jax.output.established.DiscoveryError (a ValueError): no trace for the seeds (naming
        ``output.trace_seeds``), an unknown method, test or node, alpha outside (0, 1), or the
        method's package not installed (naming the ``[compare]`` extra).
      RunError: a run directory that is not finished or is damaged.
    """
    from acslwl_jax.output import established

    if isinstance(run, RunResult):
        if run.seeds is None:
            raise ValueError("a streamed RunResult holds no tables; give its run directory instead")
        steps, seed_rows = run.steps, run.seeds
    elif isinstance(run, str | os.PathLike):
        d = pathlib.Path(run)
        if not is_finished(d):
            raise RunError(f"{d} is not a finished run (no DONE)")
        if verify:
            from acslwl_jax.output import store

            store.check_done(d)
        steps = _read_file(d, "steps.parquet", pd.read_parquet)
        seed_rows = _read_file(d, "seeds.parquet", pd.read_parquet)
    else:
        raise TypeError(f"cannot compare a {type(run).__name__}: give a RunResult or a run directory")
    table = established.discovery_table(steps, seed_rows, seeds, method, alpha, test, tiers,
                                      established.NODES if nodes is None else tuple(nodes), tau_max, progress)
    return Discovery(table, established.summary(table))
