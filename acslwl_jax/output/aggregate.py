"""Aggregation across a sweep: every finished job's tables -> one tidy table of rates.

``aggregate_table(DIR)`` walks ``DIR`` (a sweep directory ``multirun/<study>/<timestamp>``, a
study directory holding several timestamps, or one run directory) for *jobs*: directories holding
``DONE`` are finished, directories holding ``FAILED`` (a job that raised: the marker holds the
error) are failed, directories that Hydra or a job started (``.hydra/``, ``run.json``, a staging
directory, a temporary file, ...) without either are unfinished; failed and unfinished jobs are
skipped and reported (``df.attrs["failed"]``, ``df.attrs["unfinished"]``, :func:`format_table`).
Where a sweep directory (``DIR`` or one below it) holds Hydra's ``multirun.yaml``, exactly the jobs
it lists are counted: a finished directory it does not list is *stray*, reported
(``df.attrs["stray"]``) and not counted, and the jobs the sweep defines but that have no directory
at all are reported as ``df.attrs["missing"]``. A finished job whose resolved configuration hash
(:func:`acslwl_jax.output.store.config_hash`) is that of a job before it (in path order) is a
*duplicate*: the same numbers again, reported (``df.attrs["duplicates"]``) and not counted. Every
counted job is first checked against its ``DONE`` manifest (sizes, then SHA-256); a damaged job is an
:class:`AggregateError` naming the file (``verify=False`` reads the files unchecked). It returns (and
``aggregate_directory(DIR)`` also writes to ``DIR/aggregate.parquet``) one row per (counted job,
epoch):

* ``job`` (the job's directory relative to ``DIR``), ``study`` (``experiment.name``), and one column
  per configuration key that a job overrode on the command line or that differs between jobs, with
  the value of the job's *resolved* configuration (``run.json`` ``"config"``; the command-line text
  only for an older run.json without the key). A ``null`` value (e.g.
  ``surprise.detect_threshold=null``: 1 - alpha/2) is a missing value of the column, never "not
  set": every job's resolved configuration sets every key. Lists are their JSON text (``[4.5,1.5]``);
* ``epoch``, ``n_seeds`` (seeds of the job), ``n`` (seeds counted in the row's rates), ``n_active``
  (seeds still learning in the epoch), ``n_hv_active`` (seeds playing the epoch with the HV);
* for each rate NAME: ``k_NAME`` (count), ``rate_NAME`` = k / n and its Wilson 95 % interval
  ``rate_NAME_lo``, ``rate_NAME_hi`` (:func:`acslwl_jax.output.tables.wilson_interval`). NAME is
  ``detected`` (at least one latent event in the epoch), ``hv_added`` (the HV was switched on at
  the end of the epoch), ``hv_active``, ``reached``, ``reached_before`` (epoch 0),
  ``related_<SET>`` (the epoch's related-variable set is exactly SET, e.g. ``related_D+BT``;
  ``related_none``) and ``structure_<SET>`` (the seed's final HV parents = children, per job;
  ``structure_none``: no HV); the SET columns are the union over all jobs, so every row has all;
* behaviour means over the epoch's seeds ``bumps_mean``, ``steps_mean``, ``right_share_mean`` (with
  ``_sem``, the standard error) and the same before learning, ``*_mean_before`` (epoch 0);
* the job's claim verdicts on the final model (SPEC §7, ``summary.json["claims"]``,
  :mod:`acslwl_jax.output.claims`), the same on every row of the job: ``claim<id>_verdict`` (holds |
  fails | undetermined), ``claim<id>_stat``, ``claim<id>_lo``, ``claim<id>_hi`` for id 0-7, and
  ``claim<id>_last_verdict`` (``summary.json["claims_last"]``: every seed's last epoch) and
  ``claim<id>_first_verdict`` (``summary.json["claims_first"]``: the first epoch with the HV, a
  transient) beside them (missing for runs written before claims), so a sweep can be ranked by them;
  a model-world job (``env.kind=model_world``) has ``recovery_<id>_verdict/_stat/_lo/_hi`` instead
  (:mod:`acslwl_jax.output.recovery`);
* ``wall_time_s`` and ``seed_steps_per_s`` of the job (``run.json``).

**Seed-range shards** (``experiment.seed_start``, e.g. ``+sweep=shards``): finished jobs whose
overrides differ only in ``experiment.seed_start`` are one experiment split over seed ranges; they
become one group, aggregated over the union of their seeds (the ``seed`` column holds global
indices, so the rows are those of one run over all seeds): ``job`` lists the shards' directories
(joined by ``;``), ``n_shards`` counts them, ``n_seeds`` is the total, ``wall_time_s`` the sum and
``seed_steps_per_s`` the total over the summed wall time; the ``experiment.seed_start`` column is
dropped. Overlapping seed ranges in one group are an error. :func:`merge_shards` gives the merged
seeds table and the run summary (``summary.json``'s content) over all seeds of such a group.

:func:`aggregate_directory` (``figures=True``, default) also draws
the sweep's figures next to the table (:func:`acslwl_jax.output.plots.sweep_figures`): for every swept
numeric override column ``detection_rate_vs_<column>.png`` and ``related_sets_vs_<column>.png``, and
``claims.png`` (the verdicts of every job) and ``learning_curves.png`` (bumps and reach per epoch of
every job). :func:`aggregate_table` computes the table without writing anything.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pandas as pd

from acslwl_jax.output import stats, store
from acslwl_jax.output.tables import override_columns, swept_columns  # noqa: F401  (public here too)

AGGREGATE_FILE = "aggregate.parquet"
DONE = "DONE"
# Files whose presence marks a directory as a job (finished or not).
JOB_MARKERS = (".hydra", "run.json", "seeds.parquet", "steps.parquet", "summary.json", "cpts.npz", "cpts",
               store.JOURNAL, store.OWNED)
SWEEP_FILE = "multirun.yaml"
FAILED = store.FAILED
# Keys that never become columns: where and how a job wrote its files.
NOT_COLUMNS = ("output.", "experiment.name")
REQUIRED_SEED_COLUMNS = ("seed", "epoch", "epoch_active", "hv_active", "steps", "reached", "bumps",
                         "right_share", "detected", "related_set", "hv_added", "structure_set")
RATES = ("detected", "hv_added", "hv_active", "reached")
BEHAVIOUR = ("bumps", "steps", "right_share")


SHARD_KEY = "experiment.seed_start"  # jobs differing only in this override are shards of one run


class AggregateError(RuntimeError):
    """A sweep directory that cannot be aggregated (missing, empty, unreadable files)."""


# ----------------------------------------------------------------------------------------------
# Finding jobs


def find_jobs(root: os.PathLike, failed: list[pathlib.Path] | None = None,
              sweeps: list[pathlib.Path] | None = None) -> tuple[list[pathlib.Path], list[pathlib.Path]]:
    """Finished and unfinished job directories under ``root`` (recursively, sorted).

    A directory holding ``DONE`` is a finished job; one holding ``FAILED`` is a failed job (appended
    to ``failed`` when a list is given, else counted as unfinished); one holding any of
    :data:`JOB_MARKERS`, a staging directory or a temporary file of an atomic write but neither marker
    is unfinished. The walk does not descend into a job, nor into hidden directories (``.submitit``,
    ``.hydra``). The directories holding a ``multirun.yaml`` are appended to ``sweeps`` when a list
    is given.
    """
    root = pathlib.Path(root)
    finished: list[pathlib.Path] = []
    unfinished: list[pathlib.Path] = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = pathlib.Path(dirpath)
        names = set(filenames) | set(dirnames)
        if sweeps is not None and SWEEP_FILE in filenames:
            sweeps.append(here)
        if DONE in filenames:
            finished.append(here)
            dirnames[:] = []
            continue
        if FAILED in filenames:
            (failed if failed is not None else unfinished).append(here)
            dirnames[:] = []
            continue
        if any(m in names for m in JOB_MARKERS) or any(f.endswith(".tmp") for f in filenames) or \
                any(d.startswith(store.STAGING_PREFIX) for d in dirnames):
            unfinished.append(here)
            dirnames[:] = []
            continue
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "figures")
    if failed is not None:
        failed.sort()
    return sorted(finished), sorted(unfinished)


#: ``hydra.sweep.subdir`` values whose job directory names this module can compute from a sweep's
#: configuration: the default of ``conf/config.yaml`` (the override_dirname as one escaped path
#: component, :func:`acslwl_jax.output.store.path_component`) and Hydra's own default.
SUBDIRS = {"${acslwl_dirname:${hydra.job.override_dirname}}": store.path_component,
           "${hydra.job.override_dirname}": str}


def sweep_job_names(hydra_cfg) -> list[str] | None:
    """The job directory names of a basic-sweeper sweep, one per job (repeats kept), from its
    ``hydra`` configuration node; None when they cannot be computed here (another sweeper, a
    ``hydra.sweep.subdir`` not in :data:`SUBDIRS`, or anything unexpected)."""
    try:
        from hydra._internal.config_loader_impl import get_overrides_dirname
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from omegaconf import OmegaConf

        subdir = OmegaConf.to_container(hydra_cfg.sweep, resolve=False).get("subdir")
        if subdir not in SUBDIRS or not str(hydra_cfg.sweeper.get("_target_", "")).endswith("BasicSweeper"):
            return None
        params = [f"{k}={v}" for k, v in (hydra_cfg.sweeper.get("params") or {}).items()]
        params += list(hydra_cfg.overrides.task)
        parser = OverridesParser.create()
        jobs = BasicSweeper.split_arguments(parser.parse_overrides(params), None)[0]
        opts = hydra_cfg.job.config.override_dirname
        return [SUBDIRS[subdir](get_overrides_dirname(parser.parse_overrides(job), list(opts.exclude_keys),
                                                      opts.item_sep, opts.kv_sep)) for job in jobs]
    except Exception:  # noqa: BLE001 - a report that cannot be computed must not block the table
        return None


def expected_jobs(root: os.PathLike) -> list[str] | None:
    """The job directory names (relative to ``root``) of the sweep whose ``multirun.yaml`` is in
    ``root``, or None when they cannot be known here (no ``multirun.yaml``, another sweeper, or a
    ``hydra.sweep.subdir`` not in :data:`SUBDIRS`)."""
    path = pathlib.Path(root) / SWEEP_FILE
    if not path.is_file():
        return None
    try:
        from omegaconf import OmegaConf

        names = sweep_job_names(OmegaConf.load(path).hydra)
    except Exception:  # noqa: BLE001 - a report that cannot be computed must not block the table
        return None
    return None if names is None else sorted({n or "." for n in names})  # "": the sweep directory itself


@dataclasses.dataclass
class Jobs:
    """The jobs under a directory, as the aggregation counts them (:func:`select_jobs`)."""

    counted: list  # [(job directory, seeds table, run.json)] of the finished jobs that count, in path order
    unfinished: list[pathlib.Path]
    failed: list[pathlib.Path]
    stray: list[str]  # finished directories the multirun.yaml of their sweep does not list (relative)
    duplicates: list[dict]  # {"job", "same_as"}: a finished job with the configuration of an earlier one
    missing: list[str]  # jobs of a multirun.yaml without any directory (relative)
    expected: list[str] | None  # the jobs of root's own multirun.yaml


def select_jobs(root: os.PathLike, verify: bool = True) -> Jobs:
    """The jobs under ``root`` that an aggregation counts (module docstring): finished, listed by the
    ``multirun.yaml`` of their sweep where there is one, one per configuration hash, each checked
    against its ``DONE`` manifest (``verify``) and read (:func:`_read_job`).

    Raises:
      AggregateError: a counted job is damaged or unreadable (one line naming the file).
    """
    root = pathlib.Path(root)
    failed: list[pathlib.Path] = []
    sweep_dirs: list[pathlib.Path] = []
    finished, unfinished = find_jobs(root, failed=failed, sweeps=sweep_dirs)
    listed = {d: expected_jobs(d) for d in sweep_dirs}

    def rel(p: pathlib.Path, base: pathlib.Path = root) -> str:
        return p.relative_to(base).as_posix() or "."

    def is_stray(job: pathlib.Path) -> bool:
        for sweep in (job, *job.parents):  # the nearest sweep directory above the job
            if sweep in listed:
                names = listed[sweep]
                return names is not None and rel(job, sweep) not in names
            if sweep == root:
                return False
        return False

    seen = {rel(p) for p in finished + unfinished + failed}
    missing = sorted(rel(d / n) for d, names in listed.items() for n in (names or ()) if rel(d / n) not in seen)
    stray = [p for p in finished if is_stray(p)]
    counted, duplicates, first_of = [], [], {}
    for p in finished:
        if p in stray:
            continue
        seeds, run = _read_job(p, verify=verify)
        config = run.get("config")
        key = store.config_hash(config) if isinstance(config, dict) and config else None
        if key is not None and key in first_of:
            duplicates.append({"job": rel(p), "same_as": rel(first_of[key])})
            continue
        if key is not None:
            first_of[key] = p
        counted.append((p, seeds, run))
    return Jobs(counted, unfinished, failed, [rel(p) for p in stray], duplicates, missing, listed.get(root))


# ----------------------------------------------------------------------------------------------
# Overrides -> columns


def _value_of(override) -> Any:
    if override.is_sweep_override():
        return override.get_value_element_as_str()
    value = override.value()
    if isinstance(value, list | tuple | dict):
        return override.get_value_element_as_str()
    return value


def parse_overrides(overrides: Iterable[str]) -> dict[str, Any]:
    """Config-value overrides (``key=value`` strings) as ``{dotted key: value}``.

    Values are parsed with Hydra's override grammar (``0.01`` -> float, ``true`` -> bool, ``null``
    -> None, a list -> its text). Prefixes ``+``/``++`` are dropped; deletions (``~key``) and config
    group selections (``+sweep=alpha``: keys without a dot) are left out.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    out: dict[str, Any] = {}
    for text in overrides:
        try:
            (ov,) = parser.parse_overrides([text])
            key = ov.key_or_group
            if ov.is_delete():
                continue
            value = _value_of(ov)
        except Exception:  # noqa: BLE001 - keep an override the grammar rejects as raw text
            key, _, value = text.lstrip("+~").partition("=")
        if "." not in key or "/" in key:
            continue
        out[key] = value
    return out


def config_values(run: dict) -> dict[str, Any]:
    """The flat resolved configuration of a job (``run.json`` ``"config"``), lists as JSON text,
    without the keys of :data:`NOT_COLUMNS`."""
    config = run.get("config") or {}
    flat = store.flatten(config) if isinstance(config, dict) else {}
    out = {}
    for k, v in flat.items():
        if any(k.startswith(n) if n.endswith(".") else k == n for n in NOT_COLUMNS):
            continue
        out[k] = json.dumps(v, separators=(",", ":")) if isinstance(v, list | dict) else v
    return out


_UNSET = object()


def _normalise_column(values: list[Any]) -> pd.Series:
    """One dtype per override column (parquet cannot hold mixed objects)."""
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present) and len(present) == len(values):
        return pd.Series(values, dtype=bool)
    if present and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        if len(present) == len(values) and all(isinstance(v, int) for v in present):
            return pd.Series(values, dtype="int64")
        return pd.Series([math.nan if v is None else float(v) for v in values], dtype="float64")
    return pd.Series([None if v is None else str(v) for v in values], dtype=object)


# ----------------------------------------------------------------------------------------------
# One job


def _read_job(path: pathlib.Path, verify: bool = True) -> tuple[pd.DataFrame, dict]:
    """A finished job's seeds table and run.json, first checked against its ``DONE`` manifest
    (``verify``: :func:`acslwl_jax.output.store.check_done`). Raises AggregateError (one line)."""
    if verify:
        try:
            store.check_done(path)
        except store.RunDirError as err:
            raise AggregateError(str(err)) from None
    seeds_file, run_file = path / "seeds.parquet", path / "run.json"
    for f in (seeds_file, run_file):
        if not f.is_file():
            raise AggregateError(f"finished job {path} (DONE exists) has no {f.name}: "
                                 "the directory is damaged; remove its DONE to re-run it")
    try:
        seeds = pd.read_parquet(seeds_file)
    except Exception as err:  # noqa: BLE001 - any unreadable table is reported the same way
        raise AggregateError(f"cannot read {seeds_file}: {type(err).__name__}: {err}") from None
    try:
        run = json.loads(run_file.read_text())
        if not isinstance(run, dict):
            raise ValueError("not a JSON object")
    except Exception as err:  # noqa: BLE001
        raise AggregateError(f"cannot read {run_file}: {type(err).__name__}: {err}") from None
    missing = [c for c in REQUIRED_SEED_COLUMNS if c not in seeds.columns]
    if missing:
        raise AggregateError(f"{seeds_file} lacks the columns {', '.join(missing)}: "
                             "not a seeds table written by acslwl-run")
    if len(seeds) == 0:
        raise AggregateError(f"{seeds_file} has no rows")
    return seeds, run


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _add_rate(row: dict, name: str, mask, n: int | None = None) -> None:
    mask = np.asarray(mask, bool)
    n = int(mask.size) if n is None else n
    k = int(mask.sum())
    lo, hi = stats.wilson_interval(k, n)
    row[f"k_{name}"] = k
    row[f"rate_{name}"] = k / n if n else math.nan
    row[f"rate_{name}_lo"] = lo
    row[f"rate_{name}_hi"] = hi


def job_rows(seeds: pd.DataFrame, related_sets: Sequence[str],
             structure_sets: Sequence[str]) -> list[dict]:
    """One dict per epoch of one job's seeds table (the aggregate columns except job metadata)."""
    first = seeds[seeds.epoch == seeds.epoch.min()]
    n_seeds = int(first.seed.nunique())
    per_seed_structure = first.drop_duplicates("seed").structure_set.to_numpy()
    before = {b: stats.mean_sem(first[b]) for b in BEHAVIOUR}
    rows = []
    for epoch, g in seeds.groupby("epoch", sort=True):
        row: dict[str, Any] = {"epoch": int(epoch), "n_seeds": n_seeds, "n": int(len(g)),
                               "n_active": int(g.epoch_active.sum()),
                               "n_hv_active": int(g.hv_active.sum())}
        for name in RATES:
            _add_rate(row, name, g[name].to_numpy())
        _add_rate(row, "reached_before", first.reached.to_numpy())
        sets = g.related_set.to_numpy()
        for s in related_sets:
            _add_rate(row, f"related_{s}", sets == s)
        for s in structure_sets:
            _add_rate(row, f"structure_{s}", per_seed_structure == s)
        for b in BEHAVIOUR:
            row[f"{b}_mean"], row[f"{b}_sem"] = stats.mean_sem(g[b])
            row[f"{b}_mean_before"], row[f"{b}_sem_before"] = before[b]
        rows.append(row)
    return rows


def _claim_columns(path: pathlib.Path | None, summary: dict | None = None) -> dict:
    """``claim<id>_*`` (final) and ``claim<id>_first_verdict`` columns of one job from its summary.json
    (all 8 ids; missing: None / nan), or ``recovery_<id>_*`` for a model-world job."""
    from acslwl_jax.output import claims as claims_lib
    from acslwl_jax.output import recovery

    if summary is None:
        try:
            summary = json.loads((pathlib.Path(path) / "summary.json").read_text())
        except (OSError, ValueError):
            summary = {}
    if summary.get("recovery"):
        return recovery.recovery_columns(summary["recovery"])

    def by_id(key):
        try:
            return {c["id"]: c for c in summary.get(key) or []}
        except (KeyError, TypeError):
            return {}

    found, first, last = by_id("claims"), by_id("claims_first"), by_id("claims_last")

    def ordered(by):
        return [by.get(i, {"id": i, "verdict": None}) for i in sorted(claims_lib.NAMES)]

    return claims_lib.claim_columns(ordered(found), ordered(first), ordered(last))


# ----------------------------------------------------------------------------------------------
# Seed-range shards


def _shard_groups(jobs, rel) -> list[tuple[list, dict, pd.DataFrame]]:
    """Group jobs that differ only in ``experiment.seed_start`` (shards of one experiment).

    Returns ``[(members, overrides without seed_start, merged seeds table)]`` in job order; a job
    without a ``seed_start`` override is its own group. Raises AggregateError on overlapping shards.
    """
    order: list[tuple] = []
    by_key: dict[tuple, list] = {}
    for job in jobs:
        ov = parse_overrides(job[2].get("overrides") or [])
        if SHARD_KEY in ov:
            rest = {k: v for k, v in ov.items() if k != SHARD_KEY}
            key = ("shards", tuple(sorted((k, repr(v)) for k, v in rest.items())))
        else:
            rest, key = ov, ("job", rel(job[0]))
        if key not in by_key:
            by_key[key] = []
            order.append((key, rest))
        by_key[key].append(job)
    groups = []
    for key, rest in order:
        members = sorted(by_key[key], key=lambda j: int(j[1].seed.min()))
        if len(members) == 1:
            groups.append((members, rest, members[0][1]))
            continue
        seeds = pd.concat([m[1] for m in members], ignore_index=True)
        per_job = [set(m[1].seed.unique()) for m in members]
        if sum(map(len, per_job)) != len(set().union(*per_job)):
            raise AggregateError("the shards " + ", ".join(rel(m[0]) for m in members) + " (jobs differing "
                                 f"only in {SHARD_KEY}) have overlapping seed ranges; aggregate them "
                                 "separately or fix experiment.seed_start / experiment.n_seeds")
        groups.append((members, rest, seeds.sort_values(["seed", "epoch"], kind="stable")
                       .reset_index(drop=True)))
    return groups


def merge_shards(job_dirs: Iterable[os.PathLike], verify: bool = True) -> tuple[pd.DataFrame, dict]:
    """One experiment run as seed-range shards -> its seeds table and run summary over all seeds.

    Args:
      job_dirs: finished job directories of the shards (any order; disjoint seed ranges).
      verify: check each against its ``DONE`` manifest first (a damaged one is an error).

    Returns:
      ``(seeds, summary)``: the seeds tables concatenated in global seed order (identical to one
      run's ``seeds.parquet`` over the same seeds) and :func:`acslwl_jax.output.tables.summarise_run`
      over all of them (what that run's ``summary.json`` would hold: rates with Wilson intervals).

    Raises:
      AggregateError: a directory is not a finished job, lacks its CPTs (``cpts.npz`` or the
        streamed ``cpts/`` shards), or the ranges overlap.
    """
    from acslwl_jax.output import tables

    parts = []
    for d in job_dirs:
        d = pathlib.Path(d)
        if not (d / DONE).is_file():
            raise AggregateError(f"{d} is not a finished job (no DONE)")
        seeds, _ = _read_job(d, verify=verify)
        try:
            from acslwl_jax.output import stream

            cpts = stream.read_cpts(d, keys=("hv", "cpt_BT", "cpt_BT_binary", "structure", "hv_visits", "hv2",
                                             "structure2"))
            if "seed" not in cpts or len(cpts["seed"]) != seeds.seed.nunique():
                cpts["seed"] = np.sort(seeds.seed.unique())
        except Exception as err:  # noqa: BLE001
            raise AggregateError(f"cannot read the CPTs of {d}: {type(err).__name__}: {err}") from None
        control = pd.read_parquet(d / "control.parquet") if (d / "control.parquet").is_file() else None
        parts.append((seeds, cpts, d, control))
    if not parts:
        raise AggregateError("merge_shards needs at least one job directory")
    parts.sort(key=lambda p: int(p[1]["seed"][0]))
    seed_ids = np.concatenate([p[1]["seed"] for p in parts])
    if len(np.unique(seed_ids)) != len(seed_ids):
        raise AggregateError("overlapping seed ranges: " + ", ".join(str(p[2]) for p in parts))
    seeds = pd.concat([p[0] for p in parts], ignore_index=True)
    seeds = seeds.sort_values(["seed", "epoch"], kind="stable").reset_index(drop=True)
    order = np.argsort(seed_ids, kind="stable")
    keys = ["hv", "cpt_BT", "structure"] + [k for k in ("hv_visits", "cpt_BT_binary", "hv2", "structure2")
                                            if all(k in p[1] for p in parts)]
    cat = {k: np.concatenate([p[1][k] for p in parts])[order] for k in keys}
    controls = [p[3] for p in parts]
    control = (pd.concat(controls, ignore_index=True).sort_values("seed", kind="stable").reset_index(drop=True)
               if all(c is not None for c in controls) else None)
    world = hv_error = None
    try:  # a model-world experiment: scored against the truth its shards recorded
        record = json.loads((parts[0][2] / "summary.json").read_text()).get("world_truth")
    except (OSError, ValueError):
        record = None
    if record and "hv" in record:
        from acslwl_jax.output import recovery

        world = recovery.from_record(record)
        if "hv_visits" in cat:
            hv_error = recovery.hv_table_error(cat["hv"], cat["hv_visits"], world.hv)
    summary = tables.summarise_run(seeds, cat["hv"], stream.claims_bt(cat), cat["structure"].astype(bool),
                                   cat.get("hv_visits"), control, world=world, hv_error=hv_error,
                                   hv_card=stream.claims_hv_card(cat), structure2=cat.get("structure2"))
    return seeds, summary


# ----------------------------------------------------------------------------------------------
# The directory


def aggregate_table(path: os.PathLike, verify: bool = True) -> pd.DataFrame:
    """Aggregate every counted job under ``path`` into one table (see the module docstring); reads
    only (:func:`aggregate_directory` also writes it).

    Args:
      path: a sweep directory, a directory of sweeps, or one run directory.
      verify: check every counted job against its ``DONE`` manifest first (sizes, then SHA-256); a
        damaged job is an error naming the file. False reads the files unchecked.

    Returns:
      the table, one row per (counted job, epoch); ``df.attrs`` holds ``"finished"`` (the counted
      jobs) and ``"unfinished"`` (job directories relative to ``path``), ``"failed"``, ``"missing"``,
      ``"stray"``, ``"duplicates"`` (``{"job", "same_as"}``), ``"expected"`` and ``"swept"`` (swept
      override columns).

    Raises:
      AggregateError: ``path`` is not a directory, holds no finished job, or a counted job is
        damaged or its ``seeds.parquet`` / ``run.json`` is missing or unreadable.
    """
    root = pathlib.Path(path)
    if not root.exists():
        raise AggregateError(f"{root} does not exist")
    if not root.is_dir():
        raise AggregateError(f"{root} is not a directory")
    selected = select_jobs(root, verify=verify)
    unfinished, missing, expected = selected.unfinished, selected.missing, selected.expected

    def rel(p: pathlib.Path) -> str:
        return p.relative_to(root).as_posix() or "."

    failed = [{"job": rel(p), **(store.read_failed(p) or {})} for p in selected.failed]
    if not selected.counted:
        extra = (f"; {len(unfinished)} unfinished job(s) without DONE: "
                 + ", ".join(rel(p) for p in unfinished[:10])) if unfinished else ""
        if failed:
            extra += f"; {len(failed)} failed job(s): " + "; ".join(
                f"{f['job']}: {f.get('error', '?')}: {f.get('message', '')}" for f in failed[:5])
        if missing:
            extra += f"; {len(missing)} job(s) of multirun.yaml never started"
        if selected.stray:
            extra += f"; {len(selected.stray)} finished director(ies) that multirun.yaml does not list: " + \
                ", ".join(selected.stray[:10])
        raise AggregateError(f"no finished job (a directory holding DONE) under {root}{extra}")

    jobs = selected.counted
    finished = [p for p, _, _ in jobs]
    related_sets = sorted({s for _, seeds, _ in jobs for s in seeds.related_set.unique()})
    structure_sets = sorted({s for _, seeds, _ in jobs for s in seeds.structure_set.unique()})
    groups = _shard_groups(jobs, rel)
    # Columns: keys a job overrode or whose resolved value differs between groups (shards of one
    # experiment are one group and contribute their first member's configuration without the shard key).
    resolved = [{k: v for k, v in config_values(members[0][2]).items() if k != SHARD_KEY}
                for members, _, _ in groups]
    all_keys = {k for r in resolved for k in r}
    varying = {k for k in all_keys if len({json.dumps(r.get(k, "<unset>"), default=str) for r in resolved}) > 1}
    overridden = {k for _, ov, _ in groups for k in ov
                  if not any(k.startswith(n) if n.endswith(".") else k == n for n in NOT_COLUMNS)}
    keys = sorted(varying | overridden)
    # The resolved value wins; the command-line text only fills a key an older run.json lacks.
    values_of = [{k: r[k] if k in r else ov.get(k) for k in keys}
                 for r, (_, ov, _) in zip(resolved, groups, strict=True)]

    rows: list[dict] = []
    override_values: dict[str, list[Any]] = {k: [] for k in keys}
    for (members, _, seeds), ov in zip(groups, values_of, strict=True):
        runs = [run for _, _, run in members]
        study = ((runs[0].get("config") or {}).get("experiment") or {}).get("name")
        wall = [_number(r.get("wall_time_s")) for r in runs]
        rate = [_number(r.get("seed_steps_per_s")) for r in runs]
        meta = {"job": ";".join(rel(p) for p, _, _ in members), "study": study,
                "wall_time_s": float(sum(wall)),
                "seed_steps_per_s": float(sum(r * w for r, w in zip(rate, wall, strict=True)) / sum(wall))
                if len(members) > 1 else rate[0]}
        if any(SHARD_KEY in parse_overrides(r.get("overrides") or []) for r in runs):
            meta["n_shards"] = len(members)
        if len(members) == 1:
            meta.update(_claim_columns(members[0][0]))
        else:  # the claims of the experiment over all its shards' seeds
            merged = merge_shards([m[0] for m in members], verify=False)  # verified by select_jobs
            meta.update(_claim_columns(None, merged[1]))
        for r in job_rows(seeds, related_sets, structure_sets):
            rows.append({**meta, **r})
            for k in keys:
                override_values[k].append(ov.get(k))
    df = pd.DataFrame(rows)
    for i, k in enumerate(keys):
        df.insert(2 + i, k, _normalise_column(override_values[k]).to_numpy())
    if "n_shards" in df.columns:
        df["n_shards"] = df["n_shards"].fillna(1).astype("int64")
    tail = [c for c in df.columns if c.startswith(("claim", "recovery_"))] + ["wall_time_s", "seed_steps_per_s"]
    df = df[[c for c in df.columns if c not in tail] + tail]
    df = df.sort_values(["job", "epoch"], kind="stable").reset_index(drop=True)

    df.attrs.update(finished=[rel(p) for p in finished], unfinished=[rel(p) for p in unfinished],
                    failed=failed, missing=missing, expected=expected, stray=selected.stray,
                    duplicates=selected.duplicates, swept=swept_columns(df))
    return df


def aggregate_directory(path: os.PathLike, out: os.PathLike | None = None,
                        figures: bool = True, verify: bool = True) -> pd.DataFrame:
    """:func:`aggregate_table`, written to ``out`` (default ``path/aggregate.parquet``) with the
    sweep's figures in ``figures/`` next to it (:func:`acslwl_jax.output.plots.sweep_figures`).

    Returns:
      the table; ``df.attrs`` as :func:`aggregate_table`'s plus ``"out"`` (the parquet written) and
      ``"figures"`` (the PNGs written).

    Raises:
      AggregateError: as :func:`aggregate_table`, or the table or a figure cannot be written.
    """
    root = pathlib.Path(path)
    df = aggregate_table(root, verify=verify)
    out_path = pathlib.Path(out) if out is not None else root / AGGREGATE_FILE
    try:
        store.write_parquet(df, out_path)
    except Exception as err:  # noqa: BLE001
        raise AggregateError(f"cannot write {out_path}: {type(err).__name__}: {err}") from None
    written: list[str] = []
    if figures:
        from acslwl_jax.output import plots

        if (out_path.parent / "figures").is_symlink():  # never written through a planted link
            raise AggregateError(f"{out_path.parent / 'figures'} is a symbolic link: refusing to write the "
                                 "figures through it; remove it or pass figures=False (--no-figures)")
        try:
            written = [str(f) for f in plots.sweep_figures(df, out_path.parent / "figures")]
        except Exception as err:  # noqa: BLE001
            raise AggregateError(f"cannot draw the sweep's figures in {out_path.parent / 'figures'}: "
                                 f"{type(err).__name__}: {err}") from None
    df.attrs.update(out=str(out_path), figures=written)
    return df


def _pct(rate: float, lo: float, hi: float) -> str:
    if not math.isfinite(rate):
        return "-"
    return f"{100 * rate:5.1f} [{100 * lo:5.1f}, {100 * hi:5.1f}]"


def format_table(df: pd.DataFrame) -> str:
    """A human-readable summary of an aggregate table: one line per (job, epoch).

    Shows the swept override columns (or the job directory when nothing is swept), the epoch, the
    seeds, the detection / HV-added / reached rates in percent with their Wilson 95 % intervals, and
    the mean bumps; then the table's location and the unfinished jobs that were skipped.
    """
    if len(df) == 0:
        return "(empty aggregate table)"
    swept = swept_columns(df)
    keys = swept if swept else ["job"]
    view = pd.DataFrame({k: df[k].astype(str) for k in keys})
    view["epoch"] = df.epoch.astype(int)
    view["n"] = df.n.astype(int)
    for name, label in (("detected", "detected %"), ("hv_added", "HV added %"),
                        ("reached", "reached %")):
        view[label] = [_pct(r, lo, hi) for r, lo, hi in
                       zip(df[f"rate_{name}"], df[f"rate_{name}_lo"], df[f"rate_{name}_hi"],
                           strict=True)]
    view["bumps"] = [f"{v:.2f}" for v in df.bumps_mean]
    n_jobs = df.job.nunique()
    lines = [f"{n_jobs} finished job(s), {len(df)} rows (job x epoch); rates in % with Wilson 95 % "
             "intervals", view.to_string(index=False)]
    attrs = df.attrs or {}
    if attrs.get("out"):
        lines.append(f"table: {attrs['out']}")
    for fig in attrs.get("figures", []):
        lines.append(f"figure: {fig}")
    failed = attrs.get("failed") or []
    if failed:
        lines.append(f"{len(failed)} failed job(s) skipped (FAILED marker; fix the cause and re-launch "
                     "the sweep with the same hydra.sweep.dir):")
        lines.extend(f"  {f['job']}: {f.get('error', '?')}: {f.get('message', '')}" for f in failed)
    unfinished = attrs.get("unfinished") or []
    if unfinished:
        lines.append(f"{len(unfinished)} unfinished job(s) skipped (no DONE; re-launch the sweep "
                     "with the same hydra.sweep.dir to finish them):")
        lines.extend(f"  {u}" for u in unfinished)
    missing = attrs.get("missing") or []
    if missing:
        lines.append(f"{len(missing)} job(s) of the sweep (multirun.yaml) never started:")
        lines.extend(f"  {m}" for m in missing)
    stray = attrs.get("stray") or []
    if stray:
        lines.append(f"{len(stray)} finished director(ies) not counted: the sweep's multirun.yaml does not "
                     "list them (stray):")
        lines.extend(f"  {s}" for s in stray)
    duplicates = attrs.get("duplicates") or []
    if duplicates:
        lines.append(f"{len(duplicates)} job(s) not counted: the same configuration as an earlier job "
                     "(the same numbers again):")
        lines.extend(f"  {d['job']} (same configuration as {d['same_as']})" for d in duplicates)
    return "\n".join(lines)
