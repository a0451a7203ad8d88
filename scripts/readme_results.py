"""Write README's "What the default run shows" from the default run (acslwl_jax/output/report.py).

    python scripts/readme_results.py --seeds 1024      # run the default (unless finished), record, write README
    python scripts/readme_results.py                   # from the finished run in outputs/readme_default
    python scripts/readme_results.py --summary docs/reproduction/default_summary.json   # from the record
    python scripts/readme_results.py --check           # exit 1 when README differs from the record

The run is ``acslwl-run experiment.n_seeds=N output.dir=outputs/readme_default`` (SPEC defaults
otherwise; ``--seeds`` runs it unless it is finished), read with ``acslwl_jax.load_run`` (verified).
Its ``summary.json`` is recorded in ``docs/reproduction/default_summary.json``, the section is written
between README's ``<!-- BEGIN GENERATED: default-run -->`` markers from that summary alone, and
tests/test_report.py regenerates it from the record and compares it with README byte for byte.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RECORD = ROOT / "docs" / "reproduction" / "default_summary.json"
RUN_DIR = "outputs/readme_default"  # relative to the repository root, as the README prints it
BLOCK = "default-run"
GENERATOR = "python scripts/readme_results.py --seeds 1024"


def run_overrides(n_seeds: int) -> list[str]:
    """The overrides of the default run (all SPEC defaults but the number of seeds)."""
    return [f"experiment.n_seeds={n_seeds}"]


def section(summary: dict) -> str:
    """The README section of one run's summary (the run's command from its number of seeds)."""
    from acslwl_jax.output import report

    command = report.command_text(run_overrides(summary["n_seeds"]), RUN_DIR)
    return report.default_run_section(summary, command, GENERATOR, RECORD.relative_to(ROOT).as_posix())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=None, help="run the default with this many seeds unless finished")
    parser.add_argument("--run", type=pathlib.Path, default=ROOT / RUN_DIR, help="the run directory")
    parser.add_argument("--summary", type=pathlib.Path, default=None,
                        help="write from this recorded summary.json (no run is read)")
    parser.add_argument("--record", type=pathlib.Path, default=RECORD, help="where the run's summary is recorded")
    parser.add_argument("--readme", type=pathlib.Path, default=README)
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 when README differs from the record")
    args = parser.parse_args(argv)
    if args.seeds is not None and args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")

    from acslwl_jax.output import report

    if args.check or args.summary is not None:
        source = args.record if args.summary is None else args.summary
        summary = json.loads(source.read_text())
    else:
        import acslwl_jax

        if args.seeds is not None:
            report.ensure_run(args.run, run_overrides(args.seeds), cwd=ROOT, log=lambda s: print(f"[readme] {s}"))
        summary = acslwl_jax.load_run(args.run).summary
        args.record.parent.mkdir(parents=True, exist_ok=True)
        # the run's own summary.json, byte for byte (load_run verified it against DONE's manifest)
        args.record.write_bytes((args.run / "summary.json").read_bytes())
        print(f"[readme] recorded {args.record}")
    text = args.readme.read_text()
    new = report.replace_blocks(text, {BLOCK: section(summary)})
    if args.check:
        if new != text:
            print(f"[readme] {args.readme}'s section {BLOCK!r} differs from {args.record}: "
                  f"run python scripts/readme_results.py --summary {args.record}", file=sys.stderr)
            return 1
        return 0
    args.readme.write_text(new)
    print(f"[readme] wrote the section {BLOCK!r} of {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
