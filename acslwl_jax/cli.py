"""Hydra entry points: ``acslwl-run`` (one job, or a grid with ``-m``) and ``acslwl-aggregate``.

Hydra stays at this edge: the DictConfig is validated into a :class:`~acslwl_jax.config.Config`
before anything is traced; the library below never sees OmegaConf objects. A configuration error
prints one line naming the key and exits with status 2, without a traceback and before compiling.
"""

from __future__ import annotations

import logging
import os
import pathlib
import sys

from acslwl_jax.config import ConfigError, load_config, moved_sweep, register_configs

register_configs()
log = logging.getLogger("acslwl_jax.run")


def _fail(message: str, code: int = 2):
    print(f"acslwl-run: error: {message}", file=sys.stderr, flush=True)
    sys.exit(code)


def _hydra_files(dcfg, hydra_cfg) -> dict[str, str]:
    """What Hydra would write to ``.hydra/`` (``hydra.output_subdir`` is null: the job writes them
    with its other files, so a skipped job's are never rewritten)."""
    from omegaconf import OmegaConf

    return {"config.yaml": OmegaConf.to_yaml(dcfg),
            "hydra.yaml": OmegaConf.to_yaml(OmegaConf.create({"hydra": hydra_cfg})),
            "overrides.yaml": OmegaConf.to_yaml(OmegaConf.create(list(hydra_cfg.overrides.task)))}


def _hydra_main(dcfg) -> None:
    """One Hydra job."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from acslwl_jax.output import store

    try:
        cfg = load_config(dcfg)
    except ConfigError as err:
        _fail(_with_suggestions(str(err)))
    hydra_cfg = HydraConfig.get()
    runtime_dir = hydra_cfg.runtime.output_dir
    # In a sweep every job has its own directory (output.dir, when set, is the sweep's directory).
    out_dir = runtime_dir if hydra_cfg.mode == RunMode.MULTIRUN else (cfg.output.dir or runtime_dir)
    overrides = list(hydra_cfg.overrides.task)
    from acslwl_jax import api

    out_dir = pathlib.Path(out_dir)
    printer = _progress(cfg, hydra_cfg if hydra_cfg.mode == RunMode.MULTIRUN else None)
    try:
        done = api.run_directory(cfg, out_dir, overrides=overrides, progress=printer,
                                 hydra_files=_hydra_files(dcfg, hydra_cfg))
    except (ConfigError, store.RunDirError) as err:
        _fail(str(err))
    if done is None:
        # print, not log: a skipped job must not even open its directory's log file
        print(f"acslwl-run: {out_dir} is finished with this configuration (DONE, same config "
              "hash); skipped (output.resume=true)", flush=True)
        return
    _say(format_summary(*done, out_dir))


def _one_line(err: BaseException) -> str:
    """Hydra's and OmegaConf's multi-line messages as one line: the lines of the error and of its
    cause joined by "; " (an indented list, such as the available options, joined by ", "), without
    OmegaConf's ``full_key``/``object_type`` detail lines and Hydra's config search path."""
    parts: list[str] = []
    for e in (err, err.__cause__):
        if e is None:
            continue
        skipping = False
        for line in str(e).splitlines():
            text = line.strip()
            if not text or text.startswith(("full_key:", "object_type", "reference_type")):
                continue
            if not line[:1].isspace():
                skipping = text.startswith("Config search path")
                if not skipping and text not in parts:
                    parts.append(text.rstrip("."))
            elif not skipping and parts:
                parts[-1] += (" " if parts[-1].endswith(":") else ", ") + text
    return "; ".join(parts) or type(err).__name__


def _is_config_error(err: BaseException) -> bool:
    """An error of the command line or the composed configuration (not of the computation)."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    return isinstance(err, HydraException | OmegaConfBaseException) or \
        isinstance(err.__cause__, OmegaConfBaseException)


def _install_error_reporting() -> None:
    """Wrap Hydra's ``run_and_report`` so that a type error, an unknown key or a malformed override
    is one ``acslwl-run: error: ...`` line with exit status 2 (Hydra prints several lines and exits
    1), and so is an output directory Hydra cannot create. Other errors keep Hydra's report;
    ``HYDRA_FULL_ERROR=1`` keeps the full traceback."""
    from hydra._internal import utils as hydra_utils

    original = getattr(hydra_utils.run_and_report, "__wrapped__", hydra_utils.run_and_report)

    def run_and_report(func):
        try:
            return func()
        except Exception as err:  # noqa: BLE001 - sorted below: ours, or Hydra's own report
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            if _is_config_error(err):
                _fail(_with_suggestions(_one_line(err)))
            if isinstance(err, OSError) and err.filename is not None:
                _fail(f"cannot create the run directory {err.filename}: {err.strerror}")

            def again(exc: BaseException = err):
                raise exc

            return original(again)

    run_and_report.__wrapped__ = original
    hydra_utils.run_and_report = run_and_report


def _with_suggestions(message: str, argv: list[str] | None = None) -> str:
    """``message`` with "did you mean ...?" for every override of the command line whose key or group
    is unknown but close to a known one (:func:`acslwl_jax.config.suggest`)."""
    from acslwl_jax.config import suggestions

    args = [a for a in (sys.argv[1:] if argv is None else argv) if "=" in a and not a.startswith("-")]
    hints = suggestions(args)
    return "; ".join([message, *hints]) if hints else message


def run() -> None:
    """Console script ``acslwl-run``: a Hydra app with the embedded config (no files needed).

    ``acslwl-run --help`` prints the config groups and every key with its default and meaning
    (:func:`acslwl_jax.config_docs.help_text`); ``--hydra-help`` is Hydra's own. An unknown key or
    group gets one error line with "did you mean ...?" and exit status 2.
    """
    if any(a in ("--help", "-h") for a in sys.argv[1:]):
        from acslwl_jax.config_docs import help_text

        sys.stdout.write(help_text())
        sys.exit(0)
    import hydra

    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    moved = moved_sweep(sys.argv[1:])
    if moved:
        _fail(moved)
    _install_error_reporting()
    main = hydra.main(version_base="1.3", config_path="conf", config_name="config")(_hydra_main)
    main()


def aggregate(argv: list[str] | None = None) -> None:
    """Console script ``acslwl-aggregate DIR``: one table across a sweep directory.

    Reads every finished job (``DONE``) under DIR, writes ``DIR/aggregate.parquet`` (one row per
    job x epoch: the job's overrides as columns, rates with Wilson 95 % intervals, behaviour means)
    and ``DIR/figures/detection_rate_vs_<key>.png`` for every swept numeric key, and prints a
    summary. Unfinished jobs are skipped and listed. Exit status 2 when nothing can be aggregated.
    """
    import argparse

    from acslwl_jax import api

    parser = argparse.ArgumentParser(prog="acslwl-aggregate",
                                     description=aggregate.__doc__.splitlines()[0])
    parser.add_argument("directory",
                        help="a sweep directory (multirun/<study>/<timestamp>), a directory of "
                             "sweeps, or a run directory")
    parser.add_argument("--out", default=None,
                        help="output parquet (default: DIR/aggregate.parquet)")
    parser.add_argument("--no-figures", action="store_true",
                        help="do not draw the detection-rate figures")
    args = parser.parse_args(argv)
    try:
        table = api.write_aggregate(pathlib.Path(args.directory), out=args.out, figures=not args.no_figures)
    except api.AggregateError as err:
        print(f"acslwl-aggregate: error: {err}", file=sys.stderr)
        sys.exit(2)
    print(api.format_table(table))
    unfinished = table.attrs.get("unfinished") or []
    if unfinished:
        print(f"acslwl-aggregate: warning: {len(unfinished)} unfinished job(s) skipped (no DONE)",
              file=sys.stderr)


def compare(argv: list[str] | None = None) -> None:
    """Console script ``acslwl-compare A B [C ...]``: configurations side by side.

    Each argument is a finished run directory; every metric of B (and C, ...) is compared with A:
    the difference with its 95 % interval and a test (two proportions: Newcombe interval, Fisher's
    exact test; two means: Welch), Holm's correction across all of them. With one argument, a sweep
    directory: every job against the first (or ``--baseline JOB``). Prints the table; ``--csv FILE``
    also writes it. Exit status 2 when a directory cannot be read.
    """
    import argparse

    from acslwl_jax import api

    parser = argparse.ArgumentParser(prog="acslwl-compare", description=compare.__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="run directories (A is the baseline), or one sweep directory")
    parser.add_argument("--baseline", default=None, help="with a sweep directory: the job compared with the others")
    parser.add_argument("--labels", default=None, help="comma-separated names of the runs in the table")
    parser.add_argument("--epochs", default=None, help="comma-separated epochs of the per-epoch metrics "
                        "(default: every epoch both runs have)")
    parser.add_argument("--significant", action="store_true",
                        help="print only the rows with Holm-corrected p < 0.05 and the changed verdicts")
    parser.add_argument("--csv", default=None, help="also write the table to this CSV file")
    args = parser.parse_args(argv)
    epochs = [int(e) for e in args.epochs.split(",")] if args.epochs else None
    try:
        if len(args.runs) == 1:
            table = api.compare_sweep(args.runs[0], baseline=args.baseline, epochs=epochs)
        else:
            labels = args.labels.split(",") if args.labels else None
            table = api.compare(*args.runs, labels=labels, epochs=epochs)
    except (api.RunError, api.AggregateError, ValueError) as err:
        print(f"acslwl-compare: error: {err}", file=sys.stderr)
        sys.exit(2)
    print(api.format_comparison(table, significant_only=args.significant))
    if args.csv:
        table.to_csv(args.csv, index=False)
        print(f"table: {args.csv}")


def _say(text: str) -> None:
    """Report through logging (Hydra's console handler and the job log) or, with no logging set
    up, on stdout."""
    if logging.getLogger().hasHandlers():
        log.info(text)
    else:
        print(text, flush=True)


def _progress(cfg, hydra_cfg=None):
    """The job's console progress (``output.progress``; :class:`acslwl_jax.progress.Progress` on
    stderr), or None. In a sweep its lines start with ``job k/N:``."""
    if not cfg.output.progress:
        return None
    from acslwl_jax.progress import Progress

    prefix = ""
    if hydra_cfg is not None:
        from acslwl_jax.callbacks import SWEEP_JOBS_ENV

        total = os.environ.get(SWEEP_JOBS_ENV)
        prefix = f"job {int(hydra_cfg.job.num) + 1}{'/' + total if total else ''}: "
    return Progress(prefix=prefix)


def _progress_bar(cfg):
    """Phase 2's console progress as a plain ``progress(done, total, text)`` callable (what
    ``acslwl-search`` wraps around each trial): the lines and the bar of :mod:`acslwl_jax.progress`,
    closed by ``progress(None, None, None)``; None with ``output.progress=false``."""
    printer = _progress(cfg)
    if printer is None:
        return None
    n, epochs = cfg.experiment.n_seeds, cfg.experiment.max_epochs
    return printer.stage("phase 2", n * epochs, "seed-epoch", f"phase 2: {n:,} seeds x up to {epochs} epochs")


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
            f"{e}: {v['bumps']['mean']:.2f}" for e, v in sorted(per_epoch.items(), key=lambda kv: int(kv[0]))))
    conv = summary.get("convergence")
    if conv:
        lines.append(f"  stopped (converged): {100 * conv['stopped_share']:.1f}% [{100 * conv['lo']:.1f}, "
                     f"{100 * conv['hi']:.1f}], median epochs {conv['median_epochs']:g}")
    for c in summary.get("claims") or []:
        stat = "-" if c["statistic"] is None else f"{c['statistic']:.3g}"
        lines.append(f"  claim {c['id']} {c['verdict']:>12}: {stat} (n={c['n']}) {c['name']}")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    run()
