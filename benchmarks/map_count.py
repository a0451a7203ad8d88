"""Memory maps a process holds as it runs configurations one after another, and after releasing them.

XLA:CPU maps the code of every compiled executable into the process, and JAX keeps the
executables for the life of the process; Linux stops a process at ``vm.max_map_count`` maps, where
XLA crashes (``acslwl_jax/engine/compiled.py``). This script runs ``acslwl_jax.run`` once per
configuration (each with its own shapes, so each compiles), in one process with
``acslwl_jax.engine.compiled``'s automatic release switched off, and prints one JSON line: the
maps held before, after each run, and after ``compiled.release_compiled()``::

    python benchmarks/map_count.py
    python benchmarks/map_count.py --runs "+sweep=tiny experiment.n_seeds=8" "+sweep=tiny em.hv_card=3"
"""

from __future__ import annotations

import argparse
import json

DEFAULT_RUNS = ("+sweep=tiny experiment.n_seeds=8", "+sweep=tiny experiment.n_seeds=8",
                "+sweep=tiny experiment.n_seeds=40", "+sweep=tiny em.hv_card=3")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", default=list(DEFAULT_RUNS),
                    help="one quoted string of overrides per run, in order")
    a = ap.parse_args()
    import acslwl_jax as ax
    from acslwl_jax.engine import compiled

    compiled.release_if_near_map_limit = lambda fraction=0.5: False  # measure the accumulation itself
    before = compiled.map_count()
    rows = []
    for overrides in a.runs:
        ax.run(overrides=overrides.split())
        rows.append(dict(overrides=overrides, maps=compiled.map_count()))
    compiled.release_compiled()
    print(json.dumps(dict(max_map_count=compiled.map_limit(), before=before, runs=rows,
                          after_release=compiled.map_count())))


if __name__ == "__main__":
    main()
