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
    print(f"acslwl-run: error: {message}", file=sys.stderr)
    sys.exit(code)


def _hydra_main(dcfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    try:
        cfg = load_config(dcfg)
    except ConfigError as err:
        _fail(str(err))
    out_dir = cfg.output.dir or HydraConfig.get().runtime.output_dir
    overrides = list(HydraConfig.get().overrides.task)
    from acslwl_jax import job

    try:
        job.run_job(cfg, pathlib.Path(out_dir), overrides=overrides)
    except (ConfigError, job.JobError) as err:
        _fail(str(err))


def run() -> None:
    """Console script ``acslwl-run``: a Hydra app with the embedded config (no files needed)."""
    import hydra

    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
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
