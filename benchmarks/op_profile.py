"""Which XLA operations a part of a late epoch spends its time in (a ``jax.profiler`` trace, summarised).

Plays ``--epoch`` epochs of the default experiment with the engine's jitted epoch, then traces
``--calls`` calls of one part on the state before epoch ``--epoch``, as the batched epoch runs it
(blocks of ``batching.LANES`` seeds on one thread):

* ``em``: hard EM of every seed (``em.fit`` as ``epoch.fit_epoch`` calls it);
* ``agent``: the agent's tables of the current models (``epoch.agent_of``: policy table, surprise rows);
* ``observe``: the rollout with detection and the epoch's statistics (``epoch.observe_epoch``).

The trace's events are matched to the compiled module's instructions (fusions, scatters, loops)
by name; each line gives an instruction's self time (its time less that of the events it
encloses) summed over the calls, its share of all instructions' self time, how many times it ran,
its shape and the JAX operation it comes from (``op_name``). Profiling adds a fixed cost per event,
so the shares of many small events are inflated; compare shares within one trace::

    python benchmarks/op_profile.py                       # EM at epoch 8 of 1,024 seeds, 25 lines
    python benchmarks/op_profile.py --part agent --seeds 256 --epoch 2 --top 15
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile

import jax
import jax.numpy as jnp

import acslwl_jax  # noqa: F401  (the AVX pin, before JAX starts its CPU backend)
from acslwl_jax import params as acslwl_params
from acslwl_jax.config import load_config
from acslwl_jax.engine import batching
from acslwl_jax.engine import epoch as epoch_lib
from acslwl_jax.model import ddn, em

_INSTRUCTION = re.compile(r'^\s*(?:ROOT )?%?([\w.\-]+) = (\S+) .*?metadata=\{op_name="([^"]+)"', re.M)


def self_times(events: list) -> tuple[collections.Counter, collections.Counter]:
    """``(self time, count)`` per event name from complete trace events (``ph == "X"``, microseconds):
    an event's duration less that of the events it encloses on its thread."""
    by_thread = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X":
            by_thread[(e.get("pid"), e.get("tid"))].append(dict(e, child=0))
    own, count = collections.Counter(), collections.Counter()
    for evs in by_thread.values():
        evs.sort(key=lambda e: (e["ts"], -e["dur"]))
        stack: list = []
        for e in evs:
            while stack and stack[-1]["ts"] + stack[-1]["dur"] <= e["ts"]:
                stack.pop()
            if stack:
                stack[-1]["child"] += e["dur"]
            stack.append(e)
        for e in evs:
            own[e["name"]] += e["dur"] - e["child"]
            count[e["name"]] += 1
    return own, count


def summarise(hlo_text: str, events: list, top: int) -> list[dict]:
    """The ``top`` instructions of the compiled module by self time, with shape and ``op_name``."""
    meta = {m.group(1): (m.group(2), m.group(3)) for m in _INSTRUCTION.finditer(hlo_text)}
    own, count = self_times(events)
    rows = [(t, name) for name, t in own.items() if name in meta]
    total = sum(t for t, _ in rows) or 1.0
    rows.sort(reverse=True)
    return [{"instruction": name, "self_ms": round(t / 1e3, 2), "share": round(t / total, 4), "count": count[name],
             "shape": meta[name][0], "op_name": meta[name][1]} for t, name in rows[:top]]


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--part", choices=("em", "agent", "observe"), default="em")
    p.add_argument("--seeds", type=int, default=1024)
    p.add_argument("--epoch", type=int, default=8)
    p.add_argument("--calls", type=int, default=2)
    p.add_argument("--top", type=int, default=25)
    args = p.parse_args(argv)
    n = batching.padded_size(args.seeds)
    cfg = load_config(overrides={"experiment.n_seeds": n})
    if not 0 <= args.epoch < cfg.experiment.max_epochs:
        sys.exit(f"op_profile: --epoch must be in [0, {cfg.experiment.max_epochs - 1}], got {args.epoch}")
    static, params = acslwl_params.phase2_static(cfg), acslwl_params.phase2_params(cfg)
    prior = ddn.paper_prior(cfg.agent.p)
    agent0 = epoch_lib.agent_of(prior, params, static)
    carry = jax.jit(jax.vmap(lambda _: epoch_lib.init_carry(prior, static, params.rollout, agent0)))(jnp.arange(n))
    keys = batching.seed_keys(cfg.experiment.seed, 0, n)
    epoch_fn = batching.make_batched_epoch(static, with_trace=False)
    for e in range(args.epoch):
        carry, _, _ = jax.block_until_ready(epoch_fn(carry, keys, jnp.int32(e), params, prior))
    ep = jnp.int32(args.epoch)
    observe = jax.jit(batching.blocked(lambda c, k: epoch_lib.observe_epoch(c, k, ep, params, static, full=False,
                                                                              prior=None)))
    if args.part == "observe":
        fn, fn_args = observe, ((carry, keys),)
    elif args.part == "agent":
        fn, fn_args = jax.jit(batching.blocked(lambda m: epoch_lib.agent_of(m, params, static))), ((carry.model,),)
    else:
        _, _, pending = observe((carry, keys))
        data = jax.jit(jax.vmap(lambda b, new: epoch_lib.epoch_data(b, new, ep, static)))(carry.data, pending.new)

        def em_of(c, pd, d):
            prefix = em.Prefix(ep + 1, static.t_max) if static.em_data == "cumulative" else None
            return em.fit(pd.key_em, prior, epoch_lib.widen(d), pd.mask, pd.mask, params.em, method=static.em_method,
                          init=static.em_init, max_iters=static.em_max_iters, update_hv0=static.em_update_hv0,
                          track_objective=False, extra=c.counts, hv_estimator=static.em_hv_estimator,
                          tying=static.em_tying, tie_steps=static.em_tie_steps, prefix=prefix)

        fn, fn_args = jax.jit(batching.blocked(em_of)), ((carry, pending, data),)
    jax.block_until_ready(fn(*fn_args))
    hlo = fn.lower(*fn_args).compile().as_text()
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(args.calls):
                jax.block_until_ready(fn(*fn_args))
        trace = json.load(gzip.open(glob.glob(f"{tmp}/plugins/profile/*/perfetto_trace.json.gz")[0]))
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    rows = summarise(hlo, events, args.top)
    print(f"{args.part}: epoch {args.epoch} of {n} seeds, {args.calls} calls")
    for r in rows:
        print(f"{r['self_ms']:9.1f} ms {100 * r['share']:5.1f} %  x{r['count']:<6d} {r['instruction']:34s} "
              f"{r['shape'][:34]:34s} {r['op_name'][-90:]}")
    return rows


if __name__ == "__main__":
    main()
