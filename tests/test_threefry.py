"""The straight-line CPU lowering of JAX's Threefry hash (acslwl_jax.model.threefry): the same bits as
JAX's own rolled lowering, in the random numbers and in a whole run."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry_2x32

from acslwl_jax.model import threefry

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Random123's known-answer vectors of Threefry-2x32 with 20 rounds: (key, counter) -> hash.
KNOWN_ANSWERS = [
    ((0x00000000, 0x00000000), (0x00000000, 0x00000000), (0x6B200159, 0x99BA4EFE)),
    ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
    ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0)),
]

# The draws the engine makes (split, fold_in, normal, uniform), eager and jitted, vmapped like a block
# of seeds; written to the .npz named by argv[1], with whether the jitted HLO has a while loop.
DRAWS = r"""
import sys
import jax, jax.numpy as jnp, numpy as np
import acslwl_jax.model  # registers the lowering unless ACSLWL_THREEFRY=rolled

key = jax.random.PRNGKey(2026)
keys = jax.random.split(key, 37)

def block(ks, t):
    step = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, t)))(ks)
    return step, jax.vmap(lambda k: jax.random.normal(k[1], (2,)))(step), jax.vmap(
        lambda k: jax.random.uniform(k[0], (5, 11)))(step)

jitted = jax.jit(block)
out = dict(split=jax.random.split(key, 5), fold_in=jax.vmap(lambda i: jax.random.fold_in(key, i))(
    jnp.arange(300, dtype=jnp.uint32)), uniform=jax.random.uniform(key, (1000,)),
    normal=jax.random.normal(key, (257,)), bits=jax.random.bits(key, (33, 7)))
for t in (0, 7, 99):
    for name, v in zip(("keys", "normal", "uniform"), jitted(keys, t)):
        out[f"jit_{name}_{t}"] = v
out["has_while"] = np.asarray("while" in jitted.lower(keys, 0).as_text())
np.savez(sys.argv[1], **{k: np.asarray(v) for k, v in out.items()})
"""

TINY = ["experiment.n_seeds=6", "experiment.t_max=25", "experiment.max_epochs=2", "output.trace_seeds=2",
        "em.max_iters=5", "output.progress=false"]


def _env(**extra):
    env = dict(os.environ, **extra)
    if "ACSLWL_THREEFRY" not in extra:
        env.pop("ACSLWL_THREEFRY", None)
    return env


def _draws(tmp_path, name, **env):
    path = tmp_path / f"{name}.npz"
    proc = subprocess.run([sys.executable, "-c", DRAWS, str(path)], capture_output=True, text=True, timeout=300,
                          env=_env(**env), cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return dict(np.load(path))


def test_the_hash_gives_the_known_answers():
    for (k1, k2), (c1, c2), expected in KNOWN_ANSWERS:
        got = threefry.threefry2x32(*(jnp.asarray(v, jnp.uint32) for v in (k1, k2, c1, c2)))
        assert tuple(int(v) for v in got) == expected
        # and jax's own entry point, which lowers through the registered rule under jit
        got = jax.jit(threefry_2x32)(jnp.asarray([k1, k2], jnp.uint32), jnp.asarray([c1, c2], jnp.uint32))
        assert tuple(int(v) for v in got) == expected


def test_the_cpu_lowering_is_straight_line_and_gives_jax_s_bits(tmp_path):
    assert threefry.UNROLLED
    ours = _draws(tmp_path, "unrolled")
    jaxs = _draws(tmp_path, "rolled", ACSLWL_THREEFRY="rolled")
    assert not ours.pop("has_while") and jaxs.pop("has_while")  # the rule is what the jit lowers with
    assert ours.keys() == jaxs.keys()
    for name in ours:
        np.testing.assert_array_equal(ours[name], jaxs[name], err_msg=name)


def test_a_run_is_the_same_with_either_lowering(tmp_path):
    dirs = {}
    for lowering in ("unrolled", "rolled"):
        dirs[lowering] = tmp_path / lowering
        env = _env(ACSLWL_THREEFRY=lowering) if lowering == "rolled" else _env()
        proc = subprocess.run([sys.executable, "-m", "acslwl_jax.cli", *TINY, f"output.dir={dirs[lowering]}"],
                              capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr[-3000:]
    same = subprocess.run([sys.executable, str(ROOT / "scripts" / "same_run.py"), str(dirs["unrolled"]),
                           str(dirs["rolled"])], capture_output=True, text=True, timeout=120)
    assert same.returncode == 0 and same.stdout.strip().endswith("same"), same.stdout + same.stderr


def test_an_unknown_choice_warns_naming_the_allowed_values():
    proc = subprocess.run([sys.executable, "-c", "import acslwl_jax.model.threefry as t; print(t.UNROLLED)"],
                          capture_output=True, text=True, timeout=120, env=_env(ACSLWL_THREEFRY="unroled"), cwd=ROOT)
    assert proc.returncode == 0 and proc.stdout.strip() == "True", proc.stderr
    assert "ACSLWL_THREEFRY='unroled' is not one of ('unrolled', 'rolled'); using 'unrolled'" in proc.stderr
