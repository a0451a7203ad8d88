"""Hydra entry points: ``acslwl-run`` (one job, or a grid with ``-m``) and ``acslwl-aggregate``.

Hydra stays at this edge: the DictConfig is validated into a :class:`~acslwl_jax.config.Config`
before anything is traced; the library below never sees OmegaConf objects. A configuration error
prints one line naming the key and exits with status 2, without a traceback and before compiling.
"""

from __future__ import annotations

import os
import pathlib
import sys

from acslwl_jax.config import ConfigError, load_config, register_configs

register_configs()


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
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from acslwl_jax.output import store

    try:
        cfg = load_config(dcfg)
    except ConfigError as err:
        _fail(str(err))
    hydra_cfg = HydraConfig.get()
    runtime_dir = hydra_cfg.runtime.output_dir
    # In a sweep every job has its own directory (output.dir, when set, is the sweep's directory).
    out_dir = runtime_dir if hydra_cfg.mode == RunMode.MULTIRUN else (cfg.output.dir or runtime_dir)
    overrides = list(hydra_cfg.overrides.task)
    from acslwl_jax import job

    try:
        job.run_job(cfg, pathlib.Path(out_dir), overrides=overrides,
                    hydra_files=_hydra_files(dcfg, hydra_cfg))
    except (ConfigError, job.JobError, store.RunDirError) as err:
        _fail(str(err))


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
                _fail(_one_line(err))
            if isinstance(err, OSError) and err.filename is not None:
                _fail(f"cannot create the run directory {err.filename}: {err.strerror}")

            def again(exc: BaseException = err):
                raise exc

            return original(again)

    run_and_report.__wrapped__ = original
    hydra_utils.run_and_report = run_and_report


def run() -> None:
    """Console script ``acslwl-run``: a Hydra app with the embedded config (no files needed)."""
    import hydra

    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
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

    from acslwl_jax.output import aggregate as agg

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
        table = agg.aggregate_directory(pathlib.Path(args.directory), out=args.out,
                                        figures=not args.no_figures)
    except agg.AggregateError as err:
        print(f"acslwl-aggregate: error: {err}", file=sys.stderr)
        sys.exit(2)
    print(agg.format_table(table))
    unfinished = table.attrs.get("unfinished") or []
    if unfinished:
        print(f"acslwl-aggregate: warning: {len(unfinished)} unfinished job(s) skipped (no DONE)",
              file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    run()
