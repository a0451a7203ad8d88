"""Peak RSS of one chunk of the default experiment, stage by stage (docs/performance.md "Memory").

    python benchmarks/memory_stages.py --seeds 8192 --epochs 2

Prints VmRSS / VmHWM (MB, /proc/self/status) after building the chunk's initial carry, lowering,
compiling, and each epoch, and XLA's buffer sizes of the compiled epoch (arguments, outputs,
temporaries, the donated alias). Linux only.
"""

import argparse

import jax
import jax.numpy as jnp

import acslwl_jax  # noqa: F401  (the CPU ISA pin, as in a run)
from acslwl_jax import params as acslwl_params
from acslwl_jax.config import load_config
from acslwl_jax.engine import batching, epoch


def rss() -> dict:
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS", "VmHWM")):
                out[line.split(":")[0]] = int(line.split()[1]) // 1024
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=8192)
    p.add_argument("--epochs", type=int, default=2)
    args = p.parse_args()
    n = batching.padded_size(args.seeds)
    cfg = load_config(overrides={"experiment.n_seeds": n, "experiment.max_epochs": args.epochs})
    static, params = acslwl_params.phase2_static(cfg), acslwl_params.phase2_params(cfg)
    prior = acslwl_params.paper_prior(cfg)
    print("start", rss())
    # A chunk without traced seeds; a fresh jitted epoch (make_batched_epoch is memoised).
    batched = batching.make_batched_epoch(static, with_trace=False, fresh=True)
    keys = batching.seed_keys(cfg.experiment.seed, 0, n)
    carry = jax.jit(jax.vmap(lambda _: epoch.init_carry(prior, static, params.rollout)))(jnp.arange(n))
    jax.block_until_ready(carry)
    print("initial carry", rss())
    lowered = batched.lower(carry, keys, jnp.int32(0), params, prior)
    print("lowered", rss())
    compiled = lowered.compile()
    print("compiled", rss())
    ma = compiled.memory_analysis()
    if ma is not None:
        print("XLA MB: arguments", ma.argument_size_in_bytes >> 20, "outputs", ma.output_size_in_bytes >> 20,
              "temporaries", ma.temp_size_in_bytes >> 20, "aliased", ma.alias_size_in_bytes >> 20)
    for e in range(args.epochs):
        carry, summary, trace = jax.block_until_ready(compiled(carry, keys, jnp.int32(e), params, prior))
        del summary, trace
        print(f"epoch {e}", rss())


if __name__ == "__main__":
    main()
