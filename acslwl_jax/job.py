"""One job: a validated configuration in, the run directory's files out.

The directory follows :class:`acslwl_jax.output.store.RunDirectory`: one owner (a lock for the whole
job), every file written into a staging directory and moved into place at the end with ``DONE``
last (holding a manifest and the configuration hash), a resume that checks the configuration, and a
``FAILED`` marker when the job raises. Memory, disk and the output's writability are checked before
anything is traced (:mod:`acslwl_jax.preflight`). Files:

* ``seeds.parquet``, ``steps.parquet``, ``cpts.npz``, ``summary.json``, ``run.json``; with
  ``experiment.chunk_size > 0`` the tables are written chunk by chunk (parquet row groups) and the
  CPTs as shards ``cpts/part-NNNNNN.npz`` instead of ``cpts.npz`` (``acslwl_jax.output.stream``);
* ``phase1_edges.parquet`` and ``phase1.json`` when the initial DDN is learned (phase 1);
* ``figures/*.png`` with ``output.figures=true``;
* ``.hydra/`` (Hydra's composed config, when run by ``acslwl-run``);
* ``DONE``.
"""

from __future__ import annotations

import logging
import os
import pathlib
import platform
import subprocess
import sys
import time
from importlib import metadata

import numpy as np

from acslwl_jax import preflight
from acslwl_jax.config import Config, config_to_dict
from acslwl_jax.output import store

DONE = store.DONE
log = logging.getLogger("acslwl_jax.run")


class JobError(RuntimeError):
    """A job that cannot run as asked (e.g. it would overwrite a finished job)."""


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


def set_precision(cfg: Config) -> None:
    """Enable float64 when asked (must happen before any array is created), and turn on JAX's
    persistent compilation cache (``ACSLWL_CACHE_DIR``, default ``~/.cache/acslwl-jax/xla``;
    ``ACSLWL_CACHE_DIR=off`` disables it), so the jobs of a sweep compile each shape once."""
    import jax

    jax.config.update("jax_enable_x64", cfg.experiment.precision == "float64")
    cache = os.environ.get("ACSLWL_CACHE_DIR", str(pathlib.Path.home() / ".cache" / "acslwl-jax" / "xla"))
    if cache != "off" and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def load_prior_file(path: str):
    """An initial DDN from an ``.npz`` with ``cpt_D``, ``cpt_HA``, ``cpt_BT``, ``cpt_TVF``.

    Each array is ``T_X[x_next, x_prev, sf, sa]`` (column-stochastic) or already has the HV axis.
    Raises ConfigError naming ``agent.cpt_file`` on a missing file, a wrong shape or a column
    that does not sum to 1.
    """
    import jax.numpy as jnp

    from acslwl_jax.config import ConfigError
    from acslwl_jax.model import ddn as ddn_lib

    key = "agent.cpt_file"
    p = pathlib.Path(path)
    if not p.is_file():
        raise ConfigError(key, path, "must be an existing .npz file")
    names = [f"cpt_{name}" for name in ("D", "HA", "BT", "TVF")]
    arrays = {}
    try:
        # Every array is read (and its zip CRC checked) here, not lazily later; no pickles.
        with np.load(p, allow_pickle=False) as data:
            for arr_name in names:
                if arr_name not in data:
                    raise ConfigError(key, path, f"must contain the array {arr_name}")
                arrays[arr_name] = data[arr_name]
    except ConfigError:
        raise
    except ValueError as err:
        if "allow_pickle" in str(err):  # an object array
            raise ConfigError(key, path, "holds an object array; every cpt_* must be a numeric array") from None
        raise ConfigError(key, path, f"could not be read as .npz ({err})") from None
    except Exception as err:  # noqa: BLE001 - any unreadable file (bad zip, bad CRC) is an input error
        raise ConfigError(key, path, f"could not be read as .npz ({type(err).__name__}: {err})") from None
    prior = ddn_lib.paper_prior()
    cpts = []
    for arr_name, ref in zip(names, prior.cpts, strict=True):
        raw = arrays[arr_name]
        if raw.dtype.kind not in "biuf":
            raise ConfigError(key, path, f"{arr_name} must be a numeric array, got dtype {raw.dtype}")
        arr = np.asarray(raw, dtype=np.float64)
        if arr.shape == ref.shape[:-1]:
            arr = np.stack([arr, arr], axis=-1)
        if arr.shape != ref.shape:
            raise ConfigError(key, path, f"{arr_name} must have shape {ref.shape[:-1]} "
                                         f"(x_next, x_prev, sf, sa), got {arr.shape}")
        if not np.all(np.isfinite(arr)) or arr.min() < 0 or arr.max() > 1:
            raise ConfigError(key, path, f"{arr_name} entries must be probabilities in [0, 1]")
        sums = arr.sum(axis=0)
        if not np.allclose(sums, 1.0, atol=1e-5):
            bad = np.argwhere(~np.isclose(sums, 1.0, atol=1e-5))[0].tolist()
            raise ConfigError(key, path, f"every column of {arr_name} must sum to 1; column {bad} "
                                         f"sums to {sums[tuple(bad)]:.6g}")
        cpts.append(jnp.asarray(arr, dtype=ref.dtype))
    return prior._replace(cpts=tuple(cpts))


def check_output_dir(out_dir: pathlib.Path, resume: bool) -> bool:
    """True when ``out_dir`` holds a finished job (``DONE``) and ``resume`` is set.

    Raises JobError when it is finished and ``output.resume=false`` (never overwrite results). The
    full check (configuration hash, lock) is :class:`acslwl_jax.output.store.RunDirectory`'s.
    """
    if (out_dir / DONE).exists():
        if resume:
            return True
        raise JobError(f"{out_dir} holds a finished job (DONE exists) and output.resume=false: "
                       "refusing to overwrite it; choose another output.dir or remove it")
    return False


def _say(text: str, quiet: bool) -> None:
    """Report through logging (Hydra's console handler and the job log) or, with no logging set
    up, on stdout."""
    if quiet:
        return
    if logging.getLogger().hasHandlers():
        log.info(text)
    else:
        print(text, flush=True)


def run_job(cfg: Config, out_dir: pathlib.Path, overrides: list[str] | None = None,
            quiet: bool = False, hydra_files: dict[str, str] | None = None) -> dict | None:
    """Run one validated configuration and write its files into ``out_dir``.

    Args:
      cfg: a validated configuration.
      out_dir: the run directory (created if needed).
      overrides: the command-line overrides (recorded in run.json).
      quiet: print nothing.
      hydra_files: ``{name: YAML text}`` written to ``.hydra/`` with the job's files.

    Returns:
      the summary dict, or None when the job was skipped (already finished with the same
      configuration, ``output.resume=true``).

    Raises:
      ConfigError: the run does not fit the machine's memory; a bad ``agent.cpt_file``.
      acslwl_jax.output.store.RunDirError: the directory is not writable, lacks free space, is in
        use by another run, or holds a finished job of another configuration (or of any with
        ``output.resume=false``).
    """
    out_dir = pathlib.Path(out_dir)
    preflight.check_memory(cfg)  # before the directory is touched: a pure configuration check
    with store.RunDirectory(out_dir, config_to_dict(cfg), resume=cfg.output.resume,
                            wait=cfg.output.wait) as rd:
        if rd.finished:
            # print, not log: a skipped job must not even open its directory's log file
            if not quiet:
                print(f"acslwl-run: {out_dir} is finished with this configuration (DONE, same config "
                      "hash); skipped (output.resume=true)", flush=True)
            return None
        preflight.check_disk(cfg, out_dir)
        set_precision(cfg)
        # A bad CPT file fails here, before anything compiles.
        prior = load_prior_file(cfg.agent.cpt_file) if cfg.agent.initial_ddn == "file" else None
        summary, run_info = _compute_and_write(cfg, rd.staging, prior, overrides, quiet)
        for name, text in (hydra_files or {}).items():
            store.atomic_write_bytes(rd.staging / ".hydra" / name, text.encode())
        rd.commit({"n_seeds": summary["n_seeds"]})
    _say(format_summary(summary, run_info, out_dir), quiet)
    return summary


def _compute_and_write(cfg: Config, out_dir: pathlib.Path, prior, overrides: list[str] | None,
                       quiet: bool) -> tuple[dict, dict]:
    """Phases 1 and 2 of one configuration (``prior``: the initial DDN of ``initial_ddn=file``); the
    files into ``out_dir`` (the staging directory)."""
    import jax

    from acslwl_jax.engine import experiment
    from acslwl_jax.output import tables

    t_start = time.perf_counter()
    bar = _progress_bar(cfg, quiet)
    extra: dict = {}
    priors = None
    phase1_s = 0.0
    if cfg.agent.initial_ddn == "learned":
        from acslwl_jax.model import discovery

        t1 = time.perf_counter()
        learned = discovery.run_phase1(cfg)
        phase1_s = time.perf_counter() - t1
        priors = learned.priors
        store.write_parquet(learned.edges, out_dir / "phase1_edges.parquet")
        extra["phase1"] = learned.report
        store.write_json(learned.report, out_dir / "phase1.json")
        prior = None
    elif cfg.agent.initial_ddn == "paper":
        prior = experiment.make_prior(cfg)
    streamed = cfg.experiment.chunk_size > 0
    if streamed:
        # Streaming (output/stream.py): every chunk's rows and CPTs go to disk as it finishes, so
        # memory grows with chunk_size; the CPTs are shards cpts/part-NNNNNN.npz.
        from acslwl_jax.output import stream

        batch, summary = stream.run_streaming(lambda sink: experiment.run_phase2(
            cfg, prior=prior, priors_per_seed=priors, progress=bar, sink=sink), out_dir)
    else:
        batch = experiment.run_phase2(cfg, prior=prior, priors_per_seed=priors, progress=bar)
    if bar is not None:
        bar(None, None, None)
    if not streamed:
        seeds = tables.seeds_table(batch)
        steps = tables.steps_table(batch)
        final = batch.final
        structure = np.asarray(final.related) & np.asarray(final.hv_on)[:, None]
        summary = tables.summarise_run(seeds, np.asarray(final.model.hv), np.asarray(final.model.cpts[2]),
                                        structure)
        store.write_parquet(seeds, out_dir / "seeds.parquet", table="seeds")
        store.write_parquet(steps, out_dir / "steps.parquet", table="steps")
        store.write_npz(out_dir / "cpts.npz", hv=np.asarray(final.model.hv),
                        cpt_D=np.asarray(final.model.cpts[0]), cpt_HA=np.asarray(final.model.cpts[1]),
                        cpt_BT=np.asarray(final.model.cpts[2]), cpt_TVF=np.asarray(final.model.cpts[3]),
                        structure=structure, detect_epoch=np.asarray(final.detect_epoch),
                        seed=np.arange(batch.seed_start, batch.seed_start + len(structure)))
    store.write_json(summary, out_dir / "summary.json")
    wall = time.perf_counter() - t_start
    run_info = {
        "config": config_to_dict(cfg), "overrides": overrides or [], "versions": _versions(),
        "git_revision": _git_revision(), "devices": [str(d) for d in jax.devices()],
        "argv": sys.argv, "wall_time_s": wall, "phase2_wall_s": batch.timings["wall_s"],
        "first_call_s": batch.timings["first_call_s"], "phase1_wall_s": phase1_s,
        "n_chunks": batch.timings["n_chunks"], "chunk_size": batch.timings["chunk_size"],
        # Simulated seed-steps (padding lanes and masked steps included) per second of phase 2,
        # the first call's compile included.
        "seed_steps_per_s": batch.timings["simulated_seed_steps"] / max(batch.timings["wall_s"], 1e-9),
        "calibration": batch.timings.get("calibration"),
        **extra,
    }
    store.write_json(run_info, out_dir / "run.json")
    if cfg.output.figures:
        from acslwl_jax.output import plots

        if streamed:  # the tables are on disk only
            import pandas as pd

            seeds, steps = pd.read_parquet(out_dir / "seeds.parquet"), pd.read_parquet(out_dir / "steps.parquet")
        plots.run_figures(out_dir, seeds, steps, cfg)
    return summary, run_info


def _progress_bar(cfg: Config, quiet: bool):
    if quiet or not cfg.output.progress:
        return None
    from tqdm.auto import tqdm

    state: dict = {}

    def update(done, total, text):
        if done is None:
            if "bar" in state:
                state["bar"].close()
            return
        if "bar" not in state:
            state["bar"] = tqdm(total=total, desc="phase 2", unit="epoch-chunk", file=sys.stderr,
                                disable=not sys.stderr.isatty() and os.environ.get("CI") == "true")
        state["bar"].set_postfix_str(text)
        state["bar"].update(done - state["bar"].n)

    return update


def format_summary(summary: dict, run_info: dict, out_dir: pathlib.Path) -> str:
    """A short human-readable summary of a job."""
    def pct(r):
        return f"{100 * r['rate']:.1f}% [{100 * r['lo']:.1f}, {100 * r['hi']:.1f}] ({r['k']}/{r['n']})"

    lines = [f"acslwl-run: {summary['n_seeds']} seeds -> {out_dir}",
             f"  wall {run_info['wall_time_s']:.1f} s (first call incl. compile "
             f"{run_info['first_call_s']:.1f} s), {run_info['seed_steps_per_s']:.3g} seed-steps/s "
             "incl. compile",
             f"  detection in epoch 0: {pct(summary['detection_rate_epoch0'])}",
             f"  hidden variable added: {pct(summary['hv_added_rate'])}"]
    sets = sorted(summary["structure_sets"].items(), key=lambda kv: -kv[1]["k"])[:5]
    lines.append("  structures: " + ", ".join(f"{k} {100 * v['rate']:.1f}%" for k, v in sets))
    b, a = summary["before"], summary["after"]
    lines.append(f"  epoch 0: bumps {b['bumps']['mean']:.2f}, steps {b['steps']['mean']:.1f}, "
                 f"reached {100 * b['reached']['rate']:.1f}%")
    if a:
        lines.append(f"  last epoch with HV ({summary['after_n_seeds']} seeds): bumps "
                     f"{a['bumps']['mean']:.2f}, steps {a['steps']['mean']:.1f}, reached "
                     f"{100 * a['reached']['rate']:.1f}%")
    per_epoch = summary.get("per_epoch") or {}
    if per_epoch:
        lines.append("  bumps per epoch: " + ", ".join(
            f"{e}: {v['bumps']['mean']:.2f}" for e, v in sorted(per_epoch.items())))
    return "\n".join(lines)
