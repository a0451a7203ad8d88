"""Hydra entry points: ``acslwl-run`` (one job, or a grid with ``-m``) and ``acslwl-aggregate``.

Hydra stays at this edge: the DictConfig is validated into a :class:`~acslwl_jax.config.Config`
before anything is traced; the library below never sees OmegaConf objects. A configuration error
prints one line naming the key and exits with status 2, without a traceback and before compiling.
"""

from __future__ import annotations

import logging
import os
import pathlib
import signal
import sys
import threading

from acslwl_jax.config import ConfigError, load_config, moved_sweep, register_configs

register_configs()
log = logging.getLogger("acslwl_jax.run")


def _fail(message: str, code: int = 2):
    print(f"acslwl-run: error: {message}", file=sys.stderr, flush=True)
    sys.exit(code)


class RunLogHandler(logging.FileHandler):
    """Hydra's job log (``<run dir>/acslwl-run.log``, ``hydra.job_logging.handlers.file``), opened
    in append mode with ``O_NOFOLLOW``: a planted link in place of the log is never written through
    (the run directory is refused before that: :func:`acslwl_jax.output.store.check_owned`)."""

    def _open(self):
        fd = os.open(self.baseFilename, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC,
                     0o666)
        return open(fd, self.mode, encoding=self.encoding, errors=self.errors)  # noqa: SIM115 - the handler owns it


class _Interrupts:
    """SIGINT / SIGTERM while ``acslwl-run`` runs: stop within moments, whatever the main thread does.

    Python runs a signal handler only between bytecodes of the main thread, so during a long XLA
    compile (C++) Ctrl-C used to wait for the compile (~30 s), then unwind through JAX and crash at
    exit. Here CPython's C-level handler writes the signal number to a wakeup pipe (the Python-level
    handler does nothing); a watcher thread reads it at once, gives up the run directory this process
    owns (:func:`acslwl_jax.output.store.abort_active`: ``FAILED`` with reason ``interrupted``, no
    ``DONE``), prints one line and ends the process with ``os._exit(128 + signal)`` (130 for SIGINT,
    143 for SIGTERM), so no half-finished XLA work is unwound. The next run on the directory recovers
    it (the lock dies with the process). Only in the main thread; elsewhere nothing changes.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self._installed = False

    def __enter__(self) -> _Interrupts:
        if threading.current_thread() is not threading.main_thread():
            return self
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._old_fd = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        self._old = {s: signal.signal(s, self._ignore) for s in self.SIGNALS}
        self._installed = True
        threading.Thread(target=self._watch, name="acslwl-interrupts", daemon=True).start()
        return self

    @staticmethod
    def _ignore(signum, frame) -> None:  # the watcher thread acts; the main thread just carries on
        return None

    def _watch(self) -> None:
        wanted = {int(s) for s in self.SIGNALS}
        while True:
            try:
                data = os.read(self._read, 1)
            except OSError:
                return
            if not data:
                return
            if data[0] in wanted:
                self._stop(data[0])

    @staticmethod
    def _stop(signum: int) -> None:
        from acslwl_jax.output import store

        name = signal.Signals(signum).name
        try:
            marked = store.abort_active(f"interrupted by {name}")
        except Exception:  # noqa: BLE001 - the process ends either way
            marked = []
        where = (f"{', '.join(map(str, marked))} marked FAILED (reason: interrupted), nothing committed; "
                 "run the same command again to start over" if marked else
                 "no unfinished run directory was being written")
        try:
            print(f"acslwl-run: interrupted by {name}: {where}", file=sys.stderr, flush=True)
        finally:
            os._exit(128 + signum)

    def __exit__(self, *exc) -> None:
        if not self._installed:
            return
        signal.set_wakeup_fd(self._old_fd)
        for s, handler in self._old.items():
            signal.signal(s, handler)
        os.close(self._write)  # the watcher reads EOF and returns
        self._installed = False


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
    multirun = hydra_cfg.mode == RunMode.MULTIRUN
    out_dir = runtime_dir if multirun else (cfg.output.dir or runtime_dir)
    overrides = list(hydra_cfg.overrides.task)
    from acslwl_jax import api

    out_dir = pathlib.Path(out_dir)
    edge_files = [f"{hydra_cfg.job.name}.log"]  # Hydra's job log, opened when something is logged
    if multirun:
        sweep_dir = os.path.normpath(os.path.abspath(str(hydra_cfg.sweep.dir)))
        job_dir = os.path.normpath(os.path.abspath(str(out_dir)))
        if job_dir != sweep_dir and not job_dir.startswith(sweep_dir + os.sep):
            _fail(f"the job directory {out_dir} (hydra.sweep.subdir={hydra_cfg.sweep.subdir}) is outside the "
                  f"sweep directory {hydra_cfg.sweep.dir}: refusing to write there; keep '/' and '..' out of "
                  "hydra.sweep.subdir (the default escapes them: ${acslwl_dirname:...})")
        if job_dir == sweep_dir:  # a sweep without swept keys runs in the sweep directory itself
            edge_files.append("multirun.yaml")
    printer = _progress(cfg, hydra_cfg if multirun else None)
    try:
        done = api.run_directory(cfg, out_dir, overrides=overrides, progress=printer,
                                 hydra_files=_hydra_files(dcfg, hydra_cfg), edge_files=edge_files)
    except (ConfigError, store.RunDirError) as err:
        _fail(str(err))
    except OSError as err:  # anything the run directory protocol did not already turn into one line
        _fail(str(store.write_error(out_dir, err)))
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


def _type_error(err: BaseException):
    """A value of the wrong type for the schema, as the same ConfigError the Python API raises
    (:func:`acslwl_jax.config.type_error`), or None for any other error."""
    from omegaconf.errors import ValidationError

    from acslwl_jax.config import type_error

    for e in (err, err.__cause__):
        if isinstance(e, ValidationError) and getattr(e, "full_key", None):
            return type_error(str(e.full_key), getattr(e, "value", None))
    return None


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
                typed = _type_error(err)  # a wrong type: the Python API's ConfigError line
                _fail(str(typed) if typed is not None else _with_suggestions(_one_line(err)))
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
    with _Interrupts():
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
    parser.add_argument("--no-verify", action="store_true",
                        help="read the jobs without checking them against their DONE manifest (sizes "
                             "and SHA-256); by default a damaged job is an error naming the file")
    args = parser.parse_args(argv)
    try:
        table = api.write_aggregate(pathlib.Path(args.directory), out=args.out, figures=not args.no_figures,
                                    verify=not args.no_verify)
    except api.AggregateError as err:
        print(f"acslwl-aggregate: error: {err}", file=sys.stderr)
        sys.exit(2)
    print(api.format_table(table))
    unfinished = table.attrs.get("unfinished") or []
    if unfinished:
        print(f"acslwl-aggregate: warning: {len(unfinished)} unfinished job(s) skipped (no DONE)",
              file=sys.stderr)
    stray = table.attrs.get("stray") or []
    if stray:
        print(f"acslwl-aggregate: warning: {len(stray)} stray director(ies) not counted (the sweep's "
              f"multirun.yaml does not list them): {', '.join(stray[:5])}", file=sys.stderr)
    duplicates = table.attrs.get("duplicates") or []
    if duplicates:
        print(f"acslwl-aggregate: warning: {len(duplicates)} job(s) not counted, the configuration of an "
              "earlier job: " + ", ".join(f"{d['job']} (= {d['same_as']})" for d in duplicates[:5]),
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
    parser.add_argument("--no-verify", action="store_true",
                        help="read the runs without checking them against their DONE manifest")
    args = parser.parse_args(argv)
    epochs = [int(e) for e in args.epochs.split(",")] if args.epochs else None
    verify = not args.no_verify
    try:
        if len(args.runs) == 1:
            table = api.compare_sweep(args.runs[0], baseline=args.baseline, epochs=epochs, verify=verify)
        else:
            labels = args.labels.split(",") if args.labels else None
            table = api.compare(*args.runs, labels=labels, epochs=epochs, verify=verify)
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


def claim_line(c: dict) -> str:
    """One claim (or recovery) record as a line: id, verdict, statistic with its interval, n, name."""
    stat = "-" if c["statistic"] is None else f"{c['statistic']:.3g}"
    if c.get("lo") is not None and c.get("hi") is not None:
        stat += f" [{c['lo']:.3g}, {c['hi']:.3g}]"
    return f"claim {c['id']} {c['verdict']:>12}: {stat} (n={c['n']}) {c['name']}"


def learning_lines(summary: dict, run_info: dict | None = None) -> list[str]:
    """The convergence line and the one line of the learning curve (SPEC §6-§7)."""
    lines = []
    conv = summary.get("convergence") or {}
    share = conv.get("converged_share")
    if share:
        rule = ((run_info or {}).get("config") or {}).get("experiment", {}).get("stop")
        lines.append(f"  converged ({'experiment.stop=' + rule if rule else 'experiment.stop'}): "
                     f"{100 * share['rate']:.1f}% [{100 * share['lo']:.1f}, {100 * share['hi']:.1f}] "
                     f"({share['k']}/{share['n']}); not converged by epoch {conv['max_epochs']}: "
                     f"{100 * conv['not_converged_share']['rate']:.1f}%; median epochs {conv['median_epochs']:g}")
    sel = conv.get("stop_selection")
    if sel:
        from acslwl_jax.output.report import signed_interval

        lines.append(f"  stop-epoch selection ({sel['n']} seeds with replays of their final model): replays - "
                     f"convergence epoch: bumps {signed_interval(sel['bumps'])}, reach "
                     f"{signed_interval(sel['reached'], 100, 1)} pp")
    curve = summary.get("learning_curve") or {}
    if curve.get("epochs"):
        per = ", ".join(f"{e['epoch']}: {e['bumps']['mean']:.2f}/{100 * e['reached']['rate']:.0f}%"
                        for e in curve["epochs"])
        imp = curve.get("improved_share")
        tail = (f"; improved (bumps below epoch 0 in each of epochs {imp['window'][0]}-{imp['window'][-1]}): "
                f"{100 * imp['rate']:.1f}% [{100 * imp['lo']:.1f}, {100 * imp['hi']:.1f}]") if imp else ""
        lines.append(f"  learning curve (epoch: mean bumps/reach): {per}{tail}")
    return lines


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
    if summary.get("second_hv"):  # em.max_hidden = 2
        two = summary["second_hv"]
        sets2 = sorted(two["structure_sets"].items(), key=lambda kv: -kv[1]["k"])[:5]
        lines.append(f"  second hidden variable added: {pct(two['added_rate'])}; its structures: "
                     + ", ".join(f"{k} {100 * v['rate']:.1f}%" for k, v in sets2))
    b, a = summary["before"], summary["after"]
    lines.append(f"  epoch 0: bumps {b['bumps']['mean']:.2f}, steps {b['steps']['mean']:.1f}, "
                 f"reached {100 * b['reached']['rate']:.1f}%")
    if a:
        lines.append(f"  final epoch with HV ({summary['after_n_seeds']} seeds): bumps "
                     f"{a['bumps']['mean']:.2f}, steps {a['steps']['mean']:.1f}, reached "
                     f"{100 * a['reached']['rate']:.1f}%")
    lines.extend(learning_lines(summary, run_info))
    if summary.get("recovery"):
        truth = summary.get("world_truth") or {}
        lines.append(f"  model world (truth: {truth.get('related_set', '?')}): recovery of the known truth")
        for c in summary["recovery"]:
            lines.append("  " + claim_line(c))
        return "\n".join(lines)
    for key, title in (("claims", "claims (after = final model: each seed's convergence epoch, or its last)"),
                       ("claims_first", "claims_first (after = first epoch with the HV, a transient)")):
        if summary.get(key):
            lines.append(f"  {title}:")
            lines.extend("    " + claim_line(c) for c in summary[key])
    if summary.get("claims_last"):
        lines.append("  claims_last (after = every seed's last epoch: the final model on fresh keys once converged): "
                     + ", ".join(f"{c['id']} {c['verdict']}" for c in summary["claims_last"]))
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    run()
