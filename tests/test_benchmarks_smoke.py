"""benchmarks/throughput.py and benchmarks/ablation.py run end to end and write the documented JSON (no speed).

The fields checked here are the ones documented in benchmarks/README.md ("JSON fields").
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
CACHE = os.environ.get("ACSLWL_TEST_CACHE",
                       str(pathlib.Path.home() / ".cache" / "acslwl-jax-tests"))

TOP = {"schema", "command", "smoke", "complete", "machine", "settings", "runs", "reference", "targets",
       "peak_rss_mb", "wall_s"}
MACHINE = {"python", "platform", "cpu_count", "jax", "numpy", "backend", "device", "loadavg_start",
           "loadavg_end"}
SETTINGS = {"sizes", "reps", "t_max", "ref_seeds", "em_seeds", "em_ref_seeds", "pipeline_seeds",
            "profile_seeds", "layouts", "skip", "compilation_cache", "model", "dtype"}
RUN = {"isa", "xla_flags", "deterministic", "backend", "device_kind", "step", "em", "pipeline",
       "profile", "peak_rss_mb"}
STEP = {"n_seeds", "layout", "t_max", "policy", "lower_s", "compile_s", "warmup_s", "times_s", "median_s",
        "min_s", "seed_steps_per_s", "best_seed_steps_per_s", "active_fraction", "bump_rate",
        "peak_rss_mb", "device_peak_bytes", "compiled_bytes", "ratio_vs_numpy"}
EM = {"n_seeds", "layout", "n_transitions", "track_objective", "compile_s", "times_s", "median_s",
      "min_s", "per_seed_s", "seeds_per_s", "iterations_max", "iterations_mean", "peak_rss_mb", "ratio_vs_numpy",
      "ratio_vs_literal"}
PIPELINE = {"n_seeds", "t_max", "lower_s", "compile_s", "lower_compile_s", "first_execute_s",
            "first_call_s", "second_call_s", "peak_rss_mb"}
PARTS = {"tables", "meu", "env", "surprises", "p_u", "rollout"}
REF_STEP = {"n_seeds", "t_max", "executed_steps", "wall_s", "seed_steps_per_s"}
REF_EM = {"n_seeds", "wall_s", "per_seed_s", "extrapolated_s", "extrapolated_n_seeds",
          "iterations_mean", "literal"}
TARGETS = {"step_seed_steps_per_s_4096", "step_ratio_vs_numpy_4096", "pipeline_compile_s",
           "em_ratio_vs_numpy"}


def _has(d: dict, keys: set, where: str) -> None:
    missing = keys - set(d)
    assert not missing, f"{where}: missing {sorted(missing)}"


def test_smoke_json_has_documented_fields(tmp_path):
    out = tmp_path / "throughput.json"
    env = dict(os.environ)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "throughput.py"), "--smoke", "--out", str(out),
         "--cache-dir", CACHE],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads(out.read_text())
    _has(res, TOP, "top level")
    assert res["schema"] == "acslwl-throughput/2" and res["smoke"] is True and res["complete"]
    _has(res["machine"], MACHINE, "machine")
    _has(res["settings"], SETTINGS, "settings")
    # Two rows: the AVX pin of acslwl_jax (this process) and ACSLWL_DETERMINISTIC=0 (subprocess).
    assert [r["deterministic"] for r in res["runs"]] == [True, False]
    assert "--xla_cpu_max_isa=AVX" in res["runs"][0]["xla_flags"]
    assert "--xla_cpu_max_isa" not in res["runs"][1]["xla_flags"]
    for run in res["runs"]:
        _has(run, RUN, "run")
        assert sorted({r["n_seeds"] for r in run["step"]}) == sorted(res["settings"]["sizes"])
        for row in run["step"]:
            _has(row, STEP, "step row")
            assert row["seed_steps_per_s"] > 0 and len(row["times_s"]) == res["settings"]["reps"]
        assert run["em"], "at least one EM row"
        for row in run["em"]:
            _has(row, EM, "em row")
        _has(run["pipeline"], PIPELINE, "pipeline")
    _has(res["runs"][0]["profile"], {"n_seeds", "t_max", "layout", "step_tables", "parts"},
         "profile")
    _has(res["runs"][0]["profile"]["parts"], PARTS, "profile parts")
    assert res["runs"][1]["profile"] is None  # the smoke run profiles the pinned row only
    _has(res["reference"]["step"], REF_STEP, "reference step")
    _has(res["reference"]["em"], REF_EM, "reference em")
    for isa in (r["isa"] for r in res["runs"]):
        _has(res["targets"][isa], TARGETS | {"step_layout"}, f"targets {isa}")
        for key in TARGETS:
            _has(res["targets"][isa][key], {"target", "value", "reached"}, "target")
    pg = res["reference"]["pgmpy"]
    assert "decisions_per_s" in pg or "pgmpy not installed" in pg["skipped"]
    if "decisions_per_s" in pg:  # the [bench] extra is installed: EU agrees with the engine
        assert pg["max_abs_eu_diff_vs_engine"] < 1e-4 and pg["median_s"] > 0
        assert res["runs"][0]["step"][0]["ratio_vs_pgmpy"] > 0
    assert "Phase-2 step" in proc.stdout and "NumPy reference" in proc.stdout


def test_every_stand_in_of_the_ablation_changes_the_traced_step():
    """A stand-in that no longer reaches the step (the engine stopped calling the function it
    replaces) would make its row measure nothing: each one must change the lowered step loop."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import ablation
    import common

    from acslwl_jax.engine import batching, rollout
    from acslwl_jax.model import env

    params = rollout.make_rollout_params(env.EnvParams())
    keys = batching.seed_keys(0, 0, 32)
    models = common.per_seed(common.benchmark_model(), 32)

    def lowered(replacements):
        with ablation.patched(replacements):
            return common.rollout_fn("blocked", params, 3).lower(keys, models).as_text()

    variants = ablation.step_variants()
    assert set(variants) == {"engine", "all stand-ins"} | {f"stand-in: {k}" for k in ablation.STEP_PARTS}
    engine = lowered(variants["engine"])
    for name, replacements in variants.items():
        if name != "engine":
            assert lowered(replacements) != engine, f"{name} does not change the step"
    assert lowered(variants["engine"]) == engine  # the patches are undone


def test_ablation_smoke_json_has_documented_fields(tmp_path):
    out = tmp_path / "ablation.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "ablation.py"), "--smoke", "--parts", "env.step", "--no-em",
         "--out", str(out), "--cache-dir", CACHE],
        cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads(out.read_text())
    _has(res, {"schema", "command", "smoke", "machine", "settings", "step", "em", "peak_rss_mb", "wall_s"}, "top")
    assert res["schema"] == "acslwl-ablation/1" and res["smoke"] is True and res["em"] is None
    _has(res["settings"], {"n_seeds", "t_max", "em_seeds", "rounds", "layout", "parts", "em", "compilation_cache",
                           "xla_flags"}, "settings")
    _has(res["step"], {"n_seeds", "t_max", "layout", "rounds", "variants"}, "step")
    rows = res["step"]["variants"]
    assert list(rows) == ["engine", "stand-in: env.step", "all stand-ins"]
    for row in rows.values():
        _has(row, {"us_per_seed_step", "seed_steps_per_s", "saves_us", "bit_identical"}, "step row")
    assert rows["engine"]["bit_identical"] and rows["engine"]["saves_us"] == 0.0
    assert not rows["stand-in: env.step"]["bit_identical"] and not rows["all stand-ins"]["bit_identical"]
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ablation.py"), "--parts", "tables"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--parts: unknown part(s) tables" in bad.stderr


def test_em_blocks_counts_the_lane_iterations_of_each_block_order():
    """benchmarks/em_blocks.py: a block costs lanes x its slowest seed; the orders on a hand-made table."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import em_blocks
    import numpy as np
    import pandas as pd

    assert em_blocks.lane_iterations(np.array([1, 5, 2, 2]), 2) == 2 * 5 + 2 * 2
    # k = 2: the first pass costs 2 x min(2, max) per block; the second re-gathers [3] (5 - 2): 2 x 3
    assert em_blocks.two_pass(np.array([1, 5, 2, 2]), 2, 2) == 2 * 2 + 2 * 2 + 2 * 3
    # two epochs, five seeds, blocks of two; seed 4 does not fit in epoch 1
    seeds = pd.DataFrame({"seed": [0, 1, 2, 3, 4] * 2, "epoch": [0] * 5 + [1] * 5,
                          "em_ran": [True] * 9 + [False], "em_iterations": [1, 3, 1, 3, 2, 1, 4, 1, 4, 0]})
    c = em_blocks.costs(seeds, lanes=2, ks=(2,))
    assert c["iterations"] == 10 + 10
    assert c["seed order"] == (6 + 6 + 4) + (8 + 8)  # [1, 3] [1, 3] [2]; [1, 4] [1, 4]
    assert c["last fit order"] == (6 + 6 + 4) + (8 + 2)  # epoch 1 by the last fits: seeds 1, 3, 0, 2
    assert c["oracle"] == (6 + 4 + 2) + (8 + 2)


def test_compile_split_reads_the_stages_of_each_function_from_the_logs():
    """benchmarks/compile_split.py: JAX's compile log (tracing, MLIR) and XLA:CPU's timers (HLO passes,
    LLVM) of the same function add up per function, a message logged twice counts once, and another
    function's lines stay apart."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import compile_split

    log = "\n".join([
        "WARNING:2026-12-24 07:18:47,497:jax._src.dispatch:204: Finished tracing fn for jit in 2.5 sec",
        "Finished tracing fn for jit in 2.5 sec",  # JAX's logging prints the message twice: counted once
        "Finished jaxpr to MLIR module conversion jit(fn) in 0.5 sec",
        "I1224 07:23:42.487711 13124 cpu_compiler.cc:1269] Running HLO passes on [jit_fn] for CPU time: "
        "1.71 s (1707472 us) (cumulative: 1.85 s, max: 1.71 s, #called: 21)",
        "I1224 07:23:49.883007 13124 cpu_compiler.cc:2094] Compiling [jit_fn] for CPU using JIT time: "
        "7.4 s (7395025 us) (cumulative: 8.91 s, max: 7.4 s, #called: 21)",
        "Finished tracing reset for jit in 0.25 sec",
    ])
    got = compile_split.parse(log)
    assert set(got) == {"fn", "reset"}
    assert got["fn"]["trace"] == 2.5 and got["fn"]["mlir"] == 0.5
    assert abs(got["fn"]["hlo_passes"] - 1.707472) < 1e-9 and abs(got["fn"]["llvm"] - 7.395025) < 1e-9
    assert abs(got["fn"]["total"] - (2.5 + 0.5 + 1.707472 + 7.395025)) < 1e-9
    assert got["reset"] == {"trace": 0.25, "total": 0.25}



def test_op_profile_takes_each_events_time_less_the_events_it_encloses():
    """benchmarks/op_profile.py: self time on one thread, nested events subtracted, threads apart; and
    only the compiled module's instructions are listed, by self time, with their shape and op_name."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import op_profile

    events = [  # while.1 [0, 100) holds fusion.2 [10, 40) and scatter.3 [50, 60); thread 2 another scatter.3
        {"ph": "X", "pid": 1, "tid": 1, "name": "while.1", "ts": 0, "dur": 100},
        {"ph": "X", "pid": 1, "tid": 1, "name": "fusion.2", "ts": 10, "dur": 30},
        {"ph": "X", "pid": 1, "tid": 1, "name": "scatter.3", "ts": 50, "dur": 10},
        {"ph": "X", "pid": 1, "tid": 2, "name": "scatter.3", "ts": 20, "dur": 5},
        {"ph": "i", "pid": 1, "tid": 1, "name": "marker", "ts": 5},
    ]
    own, count = op_profile.self_times(events)
    assert own == {"while.1": 60, "fusion.2": 30, "scatter.3": 15} and count["scatter.3"] == 2
    hlo = ('  %fusion.2 = f32[32,64]{1,0} fusion(%p), kind=kLoop, metadata={op_name="jit(run)/while/body/add"}\n'
           '  %scatter.3 = f32[100]{0} scatter(%a, %b, %c), metadata={op_name="jit(run)/scatter-add"}\n')
    rows = op_profile.summarise(hlo, events, top=5)
    assert [r["instruction"] for r in rows] == ["fusion.2", "scatter.3"]  # while.1 is not in this module text
    assert rows[0]["shape"] == "f32[32,64]{1,0}" and rows[0]["op_name"].endswith("/add")
    assert abs(rows[0]["share"] - 30 / 45) < 1e-4 and rows[1]["count"] == 2
