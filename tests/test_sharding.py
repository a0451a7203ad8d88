"""Per-seed results do not depend on the chunk size nor on how many devices the seed axis spans.

* chunk sizes 7, 64 and all 70 seeds at once: identical ``seeds_table`` frames;
* 1 vs 4 host devices: a subprocess with ``--xla_force_host_platform_device_count=4`` (appended to
  ``XLA_FLAGS``, so the AVX pin of ``acslwl_jax`` stays) puts the keys and the carry on
  ``NamedSharding(mesh, P("seeds"))`` of a 1-D mesh and runs ``batching.make_batched_epoch``
  (a) as is (GSPMD propagates the sharding) and (b) inside ``jax.shard_map`` (each device runs
  its own blocks of seeds); both tables equal the unsharded one exactly. When
  ``experiment.run_phase2`` implements ``experiment.shard`` the config path is checked too.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pandas as pd
import pytest

from acslwl_jax import params
from acslwl_jax.config import load_config
from acslwl_jax.engine import experiment
from acslwl_jax.output import tables

ROOT = pathlib.Path(__file__).resolve().parents[1]
CACHE = os.environ.get("ACSLWL_TEST_CACHE",
                       str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))
OVERRIDES = {"experiment.n_seeds": 70, "experiment.t_max": 12, "experiment.max_epochs": 2,
             "em.max_iters": 10, "output.trace_seeds": 3}
N_DEVICES = 4
SHARD_SUPPORTED = "shard" in inspect.getsource(experiment.run_phase2)

# Runs in a fresh interpreter with 4 host devices: argv = overrides (JSON), output folder, modes.
HELPER = r'''
import json, pathlib, sys
import acslwl_jax  # noqa: F401  (keeps the AVX pin: XLA_FLAGS already holds it)
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from acslwl_jax.model import ddn
from acslwl_jax.engine import batching, epoch, experiment
from acslwl_jax.output import tables
from acslwl_jax.config import load_config
from acslwl_jax import params as acslwl_params

overrides, out, modes = json.loads(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3].split(",")
cfg = load_config(overrides=overrides)
n, n_dev = cfg.experiment.n_seeds, jax.device_count()
mesh = Mesh(np.array(jax.devices()), ("seeds",))
seeds, replicated = NamedSharding(mesh, P("seeds")), NamedSharding(mesh, P())
static = acslwl_params.phase2_static(cfg)
prior = ddn.paper_prior(cfg.agent.p)
lanes = batching.LANES
n_pad = -(-n // (lanes * n_dev)) * lanes * n_dev  # whole blocks of seeds on every device
n_traced = min(cfg.output.trace_seeds, n)
info = {"n_devices": n_dev, "n_pad": n_pad, "xla_flags": __import__("os").environ["XLA_FLAGS"]}


def run(fn):
    """run_phase2's epoch loop for one chunk of n_pad seeds, inputs sharded over the mesh."""
    keys = jax.device_put(batching.seed_keys(cfg.experiment.seed, 0, n_pad), seeds)
    params = jax.device_put(acslwl_params.phase2_params(cfg), replicated)
    carry = jax.jit(jax.vmap(lambda _: epoch.init_carry(prior, static, params.rollout)))(jnp.arange(n_pad))
    carry = jax.device_put(carry, seeds)
    summaries, traces = [], []
    for e in range(static.max_epochs):
        carry, summary, trace = fn(carry, keys, jnp.asarray(e, jnp.int32), params, prior)
        summaries.append(jax.device_get(jax.tree.map(lambda a: a[:n], summary)))
        traces.append(jax.device_get(jax.tree.map(lambda a: a[:n_traced], trace)))
    stack = lambda xs: jax.tree.map(lambda *a: np.stack(a, axis=1), *xs)  # noqa: E731
    final = jax.device_get(jax.tree.map(lambda a: a[:n], carry._replace(data=None, agent=None)))
    batch = experiment.BatchResult(stack(summaries), final, stack(traces), {})
    return tables.seeds_table(batch), summary.steps.sharding


for mode in modes:
    if mode == "config":
        cfg_shard = load_config(overrides={**overrides, "experiment.shard": True})
        batch = experiment.run_phase2(*acslwl_params.phase2_inputs(cfg_shard), prior=prior)
        table, sharding = tables.seeds_table(batch), None
    else:
        batched = batching.make_batched_epoch(static)
        if mode == "shard_map":
            batched = jax.jit(jax.shard_map(batched, mesh=mesh, check_vma=False,
                                            in_specs=(P("seeds"), P("seeds"), P(), P(), P()),
                                            out_specs=P("seeds")), donate_argnums=(0,))
        table, sharding = run(batched)
    table.to_pickle(out / f"{mode}.pkl")
    info[mode] = {"devices": None if sharding is None else len(sharding.device_set),
                  "spec": None if sharding is None else str(getattr(sharding, "spec", sharding))}
(out / "info.json").write_text(json.dumps(info))
'''


def _run_phase2(cfg):
    return experiment.run_phase2(*params.phase2_inputs(cfg), prior=params.paper_prior(cfg))


def _cfg(**experiment_fields):
    cfg = load_config(overrides=OVERRIDES)
    return dataclasses.replace(cfg, experiment=dataclasses.replace(cfg.experiment,
                                                                   **experiment_fields))


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """Start the 4-device subprocess; it runs while the in-process tests compile."""
    out = tmp_path_factory.mktemp("sharded")
    (out / "helper.py").write_text(HELPER)
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "")
                        + f" --xla_force_host_platform_device_count={N_DEVICES}").strip()
    env.setdefault("JAX_COMPILATION_CACHE_DIR", CACHE)
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    modes = ["gspmd", "shard_map"] + (["config"] if SHARD_SUPPORTED else [])
    proc = subprocess.Popen(
        [sys.executable, str(out / "helper.py"), json.dumps(OVERRIDES), str(out), ",".join(modes)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield proc, out, modes
    if proc.poll() is None:
        proc.kill()


@pytest.fixture(scope="module")
def unsharded(sharded):  # noqa: ARG001  (requested first so that the subprocess starts early)
    return tables.seeds_table(_run_phase2(_cfg(chunk_size=0)))


@pytest.fixture(scope="module")
def sharded_tables(sharded):
    proc, out, modes = sharded
    log, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, log[-4000:]
    info = json.loads((out / "info.json").read_text())
    return info, {m: pd.read_pickle(out / f"{m}.pkl") for m in modes}


@pytest.mark.parametrize("chunk", [7, 64])
def test_chunk_size_does_not_change_results(unsharded, chunk):
    table = tables.seeds_table(_run_phase2(_cfg(chunk_size=chunk)))
    pd.testing.assert_frame_equal(table, unsharded, check_exact=True)


def test_sharded_run_used_four_devices(sharded_tables):
    info, _ = sharded_tables
    assert info["n_devices"] == N_DEVICES
    assert "--xla_cpu_max_isa=AVX" in info["xla_flags"] or os.environ.get(
        "ACSLWL_DETERMINISTIC") == "0"
    # shard_map keeps the seed axis split over the 4 devices.
    assert info["shard_map"]["devices"] == N_DEVICES
    assert "seeds" in info["shard_map"]["spec"]


@pytest.mark.parametrize("mode", ["gspmd", "shard_map", "config"])
def test_sharded_equals_unsharded(sharded_tables, unsharded, mode):
    _, tables = sharded_tables
    if mode not in tables:
        pytest.skip("experiment.run_phase2 does not implement experiment.shard yet")
    pd.testing.assert_frame_equal(tables[mode], unsharded, check_exact=True)
    assert len(unsharded) == OVERRIDES["experiment.n_seeds"] * OVERRIDES["experiment.max_epochs"]


# experiment.workers: a chunk played as parts on host threads (both cores on CPU) changes no number.
WORKER_OVERRIDES = {"experiment.n_seeds": 128, "experiment.t_max": 30, "experiment.max_epochs": 3,
                    "em.max_iters": 10, "output.trace_seeds": 3}


@pytest.mark.parametrize("workers, chunk, seeds, start, expect", [
    (1, 0, 1024, 0, (1, 1024)),      # one part: one call per epoch
    (2, 0, 1024, 0, (2, 1024)),      # two parts of 512 seeds
    (2, 0, 1000, 0, (2, 1024)),      # padded to whole blocks on both parts
    (2, 0, 70, 0, (1, 96)),          # 3 blocks: parts of at least two blocks, so one part
    (2, 0, 128, 0, (2, 128)),
    (4, 0, 128, 0, (2, 128)),        # no more parts than pairs of blocks
    (2, 96, 1000, 0, (1, 96)),       # a chunk of 3 blocks stays one part
    (2, 256, 1000, 0, (2, 256)),
    (2, 0, 100, 40, (2, 128)),       # seed_start 40: 8 seeds before it are simulated and dropped
])
def test_chunk_plan_parts(workers, chunk, seeds, start, expect):
    from acslwl_jax.engine.batch import BatchSpec

    plan = experiment.ChunkPlan.of(BatchSpec(n_seeds=seeds, chunk_size=chunk, seed_start=start,
                                             workers=workers), n_devices=1)
    assert (plan.parts, plan.chunk) == expect
    # Every part holds whole blocks, and at least two of them when there are several parts.
    assert plan.chunk % (plan.parts * 32) == 0 and (plan.parts == 1 or plan.chunk // plan.parts >= 64)
    assert plan.n_chunks * plan.chunk >= plan.total


def test_workers_are_cores_by_default():
    cfg = load_config()
    assert cfg.experiment.workers == 0
    assert params.batch(cfg).workers == params.usable_cores() >= 1
    assert params.batch(load_config(overrides={"experiment.workers": 3})).workers == 3


@pytest.fixture(scope="module")
def worker_runs():
    """The same 128 seeds as one call, as two parts on two threads, and as four one-block chunks."""
    out = {}
    for name, fields in {"one": {"workers": 1}, "two_parts": {"workers": 2},
                         "one_block_chunks": {"workers": 1, "chunk_size": 32}}.items():
        overrides = {**WORKER_OVERRIDES, **{f"experiment.{k}": v for k, v in fields.items()}}
        cfg = load_config(overrides=overrides)
        static, phase, spec = params.phase2_inputs(cfg)
        batch = experiment.run_phase2(static, phase, spec, prior=params.paper_prior(cfg),
                                      control_params=params.control_params(cfg, phase))
        out[name] = (batch, experiment.ChunkPlan.of(spec, 1))
    return out


@pytest.mark.parametrize("name", ["two_parts", "one_block_chunks"])
def test_workers_and_one_block_chunks_change_no_number(worker_runs, name):
    ref, ref_plan = worker_runs["one"]
    batch, plan = worker_runs[name]
    assert ref_plan.parts == 1 and (plan.parts, plan.n_chunks) == {"two_parts": (2, 1),
                                                                   "one_block_chunks": (1, 4)}[name]
    pd.testing.assert_frame_equal(tables.seeds_table(batch), tables.seeds_table(ref), check_exact=True)
    pd.testing.assert_frame_equal(tables.steps_table(batch), tables.steps_table(ref), check_exact=True)
    for field in ("summary", "final", "control"):
        for a, b in zip(jax.tree.leaves(getattr(batch, field)), jax.tree.leaves(getattr(ref, field)), strict=True):
            np.testing.assert_array_equal(a, b)
