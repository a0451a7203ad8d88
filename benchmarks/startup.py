"""What one run compiles: XLA backend compiles of a default run in this process, by function.

Runs ``acslwl_jax.run`` once (``--seeds`` seeds, the default configuration) with JAX's monitoring
listener on ``/jax/core/compile/backend_compile_duration`` (and the tracing and lowering events),
and prints one JSON line: the number and summed seconds of backend compiles per function name,
the totals, and the same for the compiles under 0.1 s (the small op-by-op functions a process
compiles outside the jitted epoch). ``ACSLWL_CACHE_DIR=off`` (the default here) gives a cold
process; ``--cache`` keeps the persistent cache, so a warm process shows what it still compiles::

    python benchmarks/startup.py --seeds 64
    python benchmarks/startup.py --seeds 64 --cache
"""

from __future__ import annotations

import argparse
import collections
import json
import os


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=64)
    ap.add_argument("--cache", action="store_true", help="keep the persistent compilation cache")
    a = ap.parse_args()
    if not a.cache:
        os.environ["ACSLWL_CACHE_DIR"] = "off"
    import jax

    import acslwl_jax as ax

    events = []

    def listen(event, duration, **kwargs):
        if event.startswith("/jax/core/compile/"):
            events.append((event.rsplit("/", 1)[-1], kwargs.get("fun_name"), duration))

    jax.monitoring.register_event_duration_secs_listener(listen)
    ax.run(overrides=[f"experiment.n_seeds={a.seeds}"])
    backend = [(f, d) for e, f, d in events if e == "backend_compile_duration"]
    by_fn = collections.defaultdict(lambda: [0, 0.0])
    for f, d in backend:
        by_fn[f][0] += 1
        by_fn[f][1] += d
    small = [d for _, d in backend if d < 0.1]
    totals = collections.Counter()
    for e, _, d in events:
        totals[e] += d
    print(json.dumps(dict(
        n_seeds=a.seeds, cache=a.cache, backend_compiles=len(backend), backend_s=sum(d for _, d in backend),
        small_compiles=len(small), small_s=sum(small), event_totals_s=dict(totals),
        by_function={f: dict(n=n, s=s) for f, (n, s) in sorted(by_fn.items(), key=lambda kv: -kv[1][1])})))


if __name__ == "__main__":
    main()
