"""Wall time of one hard-EM fit per seed on real data, as the engine runs it (issue 21).

The data: the cumulative EM buffers (10 epochs of 100 steps) of the first ``--seeds`` seeds of a
default run (all seeds traced), each with the run's final related set as parents and children.
For each number of epochs played E in ``--epochs``, the rows past E epochs are emptied (as the
engine's buffer before epoch E) and ``em.fit_hard`` runs with ``em.Prefix(E, 100)`` (the engine's
settings: kappa, tol and max_iters of the default configuration, ``track_objective=False``)
through ``batching.blocked`` (blocks of 32 vmapped seeds, as ``run_phase2``; ``--lanes`` sets another
block size, ``batching.LANES``, for this process only), one worker; median
and minimum of ``--reps`` calls after a warm-up. Each row also gives the fits' iterations (mean,
maximum, the mean over blocks of the block's maximum: the vmapped while loop runs a block
to its slowest seed, and the histogram: seeds per iteration count) and the time of the agent's
tables of the fitted models (``engine.epoch.agent_of``: the MEU policy and the surprise tables,
built after every fit), timed the same way. Prints one JSON line, also written to ``--out``.

It uses only functions that older engines have too, so it runs on two checkouts to compare them::

    python benchmarks/em_fit.py --seeds 256
    (cd ../old-checkout && PYTHONPATH=$PWD python /path/to/this/benchmarks/em_fit.py --seeds 256)
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import time

import numpy as np
from learning import real_data  # benchmarks/learning.py, beside this file

import acslwl_jax  # noqa: F401  (the AVX pin before JAX starts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=256)
    ap.add_argument("--epochs", default="1,3,10", help="epochs played (prefix chunks), comma-separated")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results/em_fit.json")
    ap.add_argument("--lanes", type=int, default=None, help="seeds per vmapped block (default: the engine's LANES)")
    a = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from acslwl_jax import params
    from acslwl_jax.config import load_config
    from acslwl_jax.engine import batching
    from acslwl_jax.engine import epoch as epoch_lib
    from acslwl_jax.model import em

    data, mask, _ = real_data(a.seeds, tying="none")
    if a.lanes is not None:  # after the default run that real_data plays, before the fits compile
        batching.LANES = a.lanes
    lanes = batching.LANES
    cfg = load_config(overrides={"experiment.n_seeds": a.seeds})
    static, phase, _ = params.phase2_inputs(cfg)
    prior = params.paper_prior(cfg)
    t_max = cfg.experiment.t_max
    keys = jax.random.split(jax.random.PRNGKey(0), a.seeds)
    fit = jax.jit(batching.blocked(lambda k, d, m, n: em.fit_hard(
        k, prior, d, m, m, phase.em, max_iters=static.em_max_iters, track_objective=False,
        prefix=em.Prefix(n, t_max))))
    tables = jax.jit(batching.blocked(lambda m: epoch_lib.agent_of(m, phase, static)))

    def timed(f, *args):
        jax.block_until_ready(f(*args))
        times = []
        for _ in range(a.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            times.append(time.perf_counter() - t0)
        return times

    rows = []
    for epochs in (int(v) for v in a.epochs.split(",")):
        played = jnp.arange(data.x.shape[1]) < epochs * t_max
        def keep(v, played=played):
            return jnp.where(played.reshape((1, -1) + (1,) * (v.ndim - 2)), v, jnp.zeros_like(v))

        d = em.Transitions(keep(data.x), keep(data.x_next), keep(data.action), keep(data.ip_hv),
                           keep(data.utility), data.valid & played[None], data.first & played[None])
        out = jax.block_until_ready(fit((keys, d, mask), jnp.int32(epochs)))
        times = timed(fit, (keys, d, mask), jnp.int32(epochs))
        agent_times = timed(tables, (out[0],))
        it = np.asarray(out[1].iterations)
        whole = it[: it.size // lanes * lanes]  # the full blocks
        rows.append(dict(epochs=epochs, median_s=statistics.median(times), min_s=min(times),
                         per_fit_ms=1e3 * statistics.median(times) / a.seeds,
                         iterations_mean=float(it.mean()), iterations_max=int(it.max()),
                         iterations_block_max_mean=float(whole.reshape(-1, lanes).max(1).mean()),
                         iterations_histogram=np.bincount(it).tolist(),
                         agent_tables_median_s=statistics.median(agent_times), agent_tables_min_s=min(agent_times),
                         agent_tables_per_seed_ms=1e3 * statistics.median(agent_times) / a.seeds))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    doc = dict(n_seeds=a.seeds, lanes=lanes, commit=commit, engine=acslwl_jax.__file__, rows=rows)
    print(json.dumps(doc))
    with open(a.out, "w") as f:
        json.dump(doc, f, indent=1)


if __name__ == "__main__":
    main()
