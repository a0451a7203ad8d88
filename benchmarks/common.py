"""What the benchmark scripts share: process and timing helpers, the benchmark model, the batch layouts.

``throughput.py`` (the driver), ``measure.py`` (its measurements) and ``ablation.py`` import this
module from beside them (each script puts ``benchmarks/`` first on ``sys.path``). It uses only
engine functions that older checkouts also have (``hasattr`` checks), so the scripts can run on
an older engine with ``PYTHONPATH`` set to its checkout.
"""

from __future__ import annotations

import inspect
import os
import pathlib
import platform
import resource
import time

import jax
import jax.numpy as jnp
import numpy as np

import acslwl_jax  # noqa: F401  (pins the CPU ISA unless ACSLWL_DETERMINISTIC=0)
from acslwl_jax.engine import batching, epoch, rollout
from acslwl_jax.engine.worlds.detour import DETOUR
from acslwl_jax.model import ddn, em, env

FULL_MASK = np.ones(4, bool)


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB.

    Linux: ``VmHWM`` of /proc/self/status (of this process image; ``ru_maxrss`` would carry over
    the parent's peak into the unpinned subprocess); elsewhere ``ru_maxrss``.
    """
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def device_peak_bytes():
    """Peak device memory in use (GPU backends report it; None on CPU)."""
    stats = jax.devices()[0].memory_stats()
    return None if not stats else int(stats.get("peak_bytes_in_use", 0))


def compiled_bytes(compiled) -> dict | None:
    """Argument, output and temporary buffer sizes of an AOT-compiled executable."""
    try:
        m = compiled.memory_analysis()
        return {"argument": int(m.argument_size_in_bytes), "output": int(m.output_size_in_bytes),
                "temp": int(m.temp_size_in_bytes)}
    except Exception:  # noqa: BLE001  (not every backend implements it)
        return None


def timed(fn, *args, reps: int) -> tuple[list[float], object]:
    """Wall times of ``reps`` calls (each until its outputs are ready) and the last output."""
    times, out = [], None
    for _ in range(reps):
        del out
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times, out


def machine_info() -> dict:
    dev = jax.devices()[0]
    return {
        "python": platform.python_version(), "platform": platform.platform(),
        "processor": platform.processor(), "cpu_count": os.cpu_count(),
        "jax": jax.__version__, "numpy": np.__version__, "backend": jax.default_backend(),
        "device": f"{dev.platform}:{dev.device_kind} x{jax.device_count()}"
                  f"{f' ({os.cpu_count()} CPU cores)' if dev.platform == 'cpu' else ''}",
        "loadavg_start": [round(v, 2) for v in os.getloadavg()],
    }


def benchmark_model(seed: int = 0) -> ddn.DDN:
    """The paper prior with an active hidden variable on every variable (full mask).

    P(HV=1 | x) uniform in [0.1, 0.9] over the 220 states; the h = 1 slices are an even mixture
    of the prior and a random column-stochastic table. Deterministic in ``seed``.
    """
    rng = np.random.default_rng(seed)
    prior = ddn.paper_prior()
    cpts = []
    for t in prior.cpts:
        t = np.asarray(t, np.float64)
        noise = rng.gamma(1.0, size=t.shape[:-1])
        noise /= noise.sum(axis=0, keepdims=True)
        cpts.append(np.stack([t[..., 0], 0.5 * t[..., 0] + 0.5 * noise], axis=-1))
    return ddn.DDN(cpts=tuple(jnp.asarray(c, jnp.float32) for c in cpts),
                   hv=jnp.asarray(rng.uniform(0.1, 0.9, size=ddn.HV_SHAPE), jnp.float32),
                   parents=jnp.ones(4, bool), children=jnp.ones(4, bool))


def per_seed(tree, n: int):
    """``n`` materialised copies along a new leading axis (one model per seed, as in phase 2)."""
    return jax.tree.map(lambda a: jnp.array(jnp.broadcast_to(a, (n,) + a.shape)), tree)


def carries_policy() -> bool:
    """The engine carries each seed's MEU table between fits (``ddn.Policy``, third round)."""
    return hasattr(ddn, "policy_of")


def rollout_fn(layout: str, params, t_max: int, carried: bool = False):
    """The batched step loop: ``vmap`` = jit(vmap(rollout)); ``blocked`` = the engine's layout
    (``batching.blocked``: lax.map over blocks of LANES vmapped seeds, as in run_phase2).
    ``carried``: the function takes a third argument, each seed's ``ddn.Policy``, computed once
    outside as ``run_phase2`` carries it from the last fit (otherwise the rollout builds it)."""
    def one(k, m, pol=None):
        return (rollout.rollout(k, DETOUR, params.env, m, params, t_max, pol) if carried
                else rollout.rollout(k, DETOUR, params.env, m, params, t_max))

    if layout == "vmap":
        return jax.jit(jax.vmap(one))
    run = batching.blocked(one)
    if carried:
        return jax.jit(lambda k, m, pol: run((k, m, pol)))
    return jax.jit(lambda k, m: run((k, m)))


def layouts() -> list[str]:
    """The layouts this engine has (``blocked`` since batching.blocked exists)."""
    return ["vmap"] + (["blocked"] if hasattr(batching, "blocked") else [])


def batch(layout: str, fn):
    """A per-seed function over a leading seed axis: ``vmap`` or the engine's ``blocked``."""
    if layout == "vmap":
        return jax.jit(jax.vmap(fn))
    run = batching.blocked(fn)
    return jax.jit(lambda *args: run(args))


def em_data(n: int, t_max: int) -> em.Transitions:
    """EM data of ``n`` seeds: one paper-prior epoch each (the data of phase 2's first EM)."""
    params = rollout.make_rollout_params(env.EnvParams())
    prior = ddn.paper_prior()
    run = jax.jit(jax.vmap(lambda k: epoch.trace_transitions(
        rollout.rollout(k, DETOUR, params.env, prior, params, t_max))))
    return jax.block_until_ready(run(batching.seed_keys(1, 0, n)))


def fit_kwargs(track_objective: bool) -> dict:
    """``track_objective`` for em.fit_hard when the engine has it (run_phase2 turns it off)."""
    if "track_objective" in inspect.signature(em.fit_hard).parameters:
        return {"track_objective": track_objective}
    return {}
