"""Wall time of phase 2 of the default experiment (every epoch: rollout, detection, EM, stopping).

Times ``experiment.run_phase2`` on ``--seeds`` seeds with the default configuration (10 epochs of
100 steps, em.data=cumulative, stop=visited_tv, the no-fence control), in memory, after a
warm-up call that compiles; prints one JSON line: seeds, epochs, wall (median of ``--reps``),
the first call (compile included), seed-epochs/s and seed-steps/s (``seeds * epochs * t_max``
per second of the whole loop: EM, summaries and the control epoch included), and the per-epoch
share of seeds that ran EM. ``epoch_fn_memoised`` says whether the engine reuses its jitted
epoch across calls (``experiment.make_batched_epoch`` memoised, from commit "memoise the jitted
epoch"); engines before that trace and compile the epoch in every ``run_phase2`` call (~15 s on
2 cores), so their ``walls_s`` include a compile. ``epoch_s`` times the last repetition epoch
by epoch (its first entry: the control epoch, epoch 0 and any compile); ``epochs_1_on_s``, the
sum of the others, compares engines without the compile. ``cpu_per_wall`` is the process's CPU
time over the wall time of the repetitions (how many cores phase 2 kept busy); ``--workers N`` sets
``experiment.workers`` (engines from the commit that added it; their default 0 = one per core).
Run it on two checkouts in the same session to compare engines::

    python benchmarks/phase2.py --seeds 2048 --reps 3
    (cd ../old-checkout && PYTHONPATH=$PWD python benchmarks/phase2.py --seeds 2048 --reps 3)
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import yaml

import acslwl_jax  # noqa: F401  (the AVX pin before JAX starts)
from acslwl_jax import params
from acslwl_jax.config import load_config
from acslwl_jax.engine import experiment


def memoised() -> bool:
    """Whether the engine reuses its jitted epoch across run_phase2 calls (this script also runs on
    older checkouts: the memo lived in engine/experiment.py, now in engine/batching.py)."""
    import importlib

    for name in ("acslwl_jax.engine.batching", "acslwl_jax.engine.experiment"):
        try:
            if hasattr(importlib.import_module(name), "cached_batched_epoch"):
                return True
        except ImportError:
            continue
    return False


def threefry_lowering() -> str:
    """Which CPU lowering of JAX's Threefry hash the engine registered (an engine before
    ``acslwl_jax.model.threefry`` used JAX's own, the rolled loop)."""
    try:
        from acslwl_jax.model import threefry
    except ImportError:
        return "rolled"
    return "unrolled" if threefry.UNROLLED else "rolled"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=2048)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("--workers", type=int, default=None,
                   help="experiment.workers (default: the config's, 0 = one per core on engines that have it)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a config override (repeatable), e.g. experiment.stop=visited_tv to give an older "
                        "engine's default stop rule")
    args = p.parse_args()
    overrides = {"experiment.n_seeds": args.seeds, "output.trace_seeds": 0}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = yaml.safe_load(value)
    if args.workers is not None:
        overrides["experiment.workers"] = args.workers
    cfg = load_config(overrides=overrides)
    static, phase, spec = params.phase2_inputs(cfg)
    prior = params.paper_prior(cfg)
    # The HV slots em.hv_card / em.max_hidden need (an older engine, without these keys, keeps its prior).
    slots = 4 if getattr(cfg.em, "max_hidden", 1) == 2 else getattr(cfg.em, "hv_card", 2)
    if slots != 2:
        from acslwl_jax.model import ddn

        prior = ddn.with_hv_card(prior, slots)
    control = params.control_params(cfg, phase)

    marks: list[float] = []

    def once():
        marks.clear()
        t0 = time.perf_counter()
        marks.append(t0)
        batch = experiment.run_phase2(static, phase, spec, prior=prior, control_params=control,
                                      progress=lambda *_: marks.append(time.perf_counter()))
        return time.perf_counter() - t0, batch

    first, batch = once()
    cpu0 = time.process_time()
    walls = [once()[0] for _ in range(args.reps)]
    cpu_s = time.process_time() - cpu0
    # The last repetition, epoch by epoch (the host waits for each epoch's summary): the first
    # entry holds the control epoch and epoch 0 (and an engine's compile, if it does not memoise).
    epoch_s = np.diff(marks).round(3).tolist()
    wall = statistics.median(walls)
    seed_epochs = args.seeds * static.max_epochs
    out = {"n_seeds": args.seeds, "max_epochs": static.max_epochs, "t_max": static.t_max,
           "first_call_s": first, "walls_s": walls, "wall_s": wall,
           "epoch_fn_memoised": memoised(), "workers": getattr(spec, "workers", 1), "set": args.set,
           "cpu_per_wall": cpu_s / sum(walls),
           "epoch_s": epoch_s, "epochs_1_on_s": float(sum(epoch_s[1:])),
           "seed_epochs_per_s": seed_epochs / wall, "seed_steps_per_s": seed_epochs * static.t_max / wall,
           "em_share_per_epoch": np.asarray(batch.summary.em_ran).mean(axis=0).round(3).tolist(),
           "threefry": threefry_lowering()}
    line = json.dumps(out)
    print(line)
    if args.out:
        with open(args.out, "w") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
