"""Throughput of the engine against the plain NumPy reference (see benchmarks/README.md).

One process, one run, four measurements (the JSON fields are documented in benchmarks/README.md):

1. **Phase-2 step**: seed-steps per second of ``jit(vmap(rollout.rollout))`` (one epoch of
   ``--t-max`` steps: MEU, act, observe, surprises) with the hidden variable active (P(HV=1|x) > 0,
   every variable a parent and a child, one model per seed as in phase 2), for each ``--sizes``;
   AOT compile time, median (and min) of ``--reps`` timed calls after a warm-up call
   (``block_until_ready``), peak RSS. The NumPy reference (``acslwl_jax/reference/numpy_reference.py``: a Python loop
   over seeds, steps and the 55 actions) runs ``--ref-seeds`` x ``--t-max`` steps of the same model.
2. **EM**: ``jit(vmap(em.fit_hard))`` on ``--em-seeds`` x ``--t-max`` transitions of paper-prior
   rollouts (full mask, tol 1e-6, max 100 iterations) against the NumPy Algorithm 1 loop on
   ``--em-ref-seeds`` of them, extrapolated per seed.
3. **Pipeline compile**: lowering and compiling ``batching.make_batched_epoch`` (rollout,
   detection, EM, summaries of one epoch; default config) and its first and second execution.
4. **Profile** of the step's parts (MEU, environment, surprises) at one size, each part alone in a
   ``lax.scan`` of ``--t-max`` steps over per-step inputs.

Measurements 1-4 of the engine are repeated in a subprocess with ``ACSLWL_DETERMINISTIC=0`` (XLA's
default CPU ISA instead of the AVX pin of ``acslwl_jax/__init__.py``; XLA flags are read when the
backend starts, hence a subprocess): the second row of every engine table.

This file is the driver (arguments, the ISA subprocess, the report); the measurements are in
``measure.py``, the shared helpers in ``common.py``, and what each part of the step costs in
``ablation.py``.

Usage::

    python benchmarks/throughput.py                     # the full run of docs/performance.md
    python benchmarks/throughput.py --smoke --out /tmp/t.json
    python benchmarks/throughput.py --sizes 4096,65536 --isa pinned   # e.g. on a GPU
"""

from __future__ import annotations

import os
import sys

# Before acslwl_jax pins the ISA: the flags that the unpinned subprocess must start from.
_ORIGINAL_XLA_FLAGS = os.environ.get("XLA_FLAGS")

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
from common import em_data, layouts, machine_info, peak_rss_mb  # noqa: E402  (benchmarks/, beside this file)
from measure import (  # noqa: E402
    bench_em,
    bench_pgmpy,
    bench_pipeline,
    bench_profile,
    bench_reference_em,
    bench_reference_step,
    bench_step,
)

HERE = pathlib.Path(__file__).resolve().parent
SCHEMA = "acslwl-throughput/2"
TARGETS = {  # from the issue
    "step_seed_steps_per_s_4096": 2e6,
    "step_ratio_vs_numpy_4096": 300.0,
    "pipeline_compile_s": 10.0,
    "em_ratio_vs_numpy": 1000.0,
}

jax.config.update("jax_enable_compilation_cache", False)  # measure real compiles


def engine_run(args, isa_label: str, run: dict | None = None, checkpoint=lambda: None
               ) -> tuple[dict, object]:
    """Every engine measurement of this process (one ISA setting) into ``run``, and the EM data
    (``em.Transitions``, which the NumPy reference then fits).

    Parts listed in ``args.skip`` are left out (their fields are then empty or null);
    ``checkpoint()`` is called after each part (the caller writes the partial JSON).
    """
    from acslwl_jax.model import threefry

    lowering = "unrolled" if threefry.UNROLLED else "rolled"
    print(f"engine, {isa_label}, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, Threefry {lowering}", flush=True)
    run = {} if run is None else run
    run.update({"isa": isa_label, "xla_flags": os.environ.get("XLA_FLAGS", ""),
                "deterministic": os.environ.get("ACSLWL_DETERMINISTIC", "1") != "0", "threefry": lowering,
                "backend": jax.default_backend(), "device_kind": jax.devices()[0].device_kind,
                "step": [], "em": [], "pipeline": None, "profile": None,
                "peak_rss_mb": peak_rss_mb()})
    names = [name for name in args.layouts if name in layouts()]
    if "step" not in args.skip:
        run["step"] = bench_step(args.sizes, args.t_max, args.reps, names)
        checkpoint()
    data = em_data(args.em_seeds, args.t_max)
    if "em" not in args.skip:
        run["em"] = bench_em(data, args.reps, names)
        checkpoint()
    if "pipeline" not in args.skip:
        run["pipeline"] = bench_pipeline(args.pipeline_seeds, args.smoke)
        checkpoint()
    if args.profile and "profile" not in args.skip:
        profile_layout = names[-1] if names else "vmap"  # the last layout asked for
        run["profile"] = bench_profile(args.profile_seeds, args.t_max, args.reps, profile_layout,
                                       run["step"])
    run["peak_rss_mb"] = peak_rss_mb()
    return run, data


def unpinned_run(args) -> dict:
    """The engine measurements again, in a subprocess with ACSLWL_DETERMINISTIC=0 and XLA_FLAGS
    without ``--xla_cpu_max_isa`` (XLA's default, i.e. the host's widest, ISA)."""
    child_env = dict(os.environ)
    child_env["ACSLWL_DETERMINISTIC"] = "0"
    # XLA's default ISA: drop any ISA cap (also one inherited from a parent that pinned it).
    flags = [f for f in (_ORIGINAL_XLA_FLAGS or "").split()
             if not f.startswith("--xla_cpu_max_isa")]
    child_env["XLA_FLAGS"] = " ".join(flags)
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "child.json"
        cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--child", "--out", str(out),
               "--sizes", ",".join(map(str, args.sizes)), "--reps", str(args.reps),
               "--layouts", ",".join(args.layouts),
               "--t-max", str(args.t_max), "--em-seeds", str(args.em_seeds),
               "--pipeline-seeds", str(args.pipeline_seeds),
               "--profile-seeds", str(args.profile_seeds)]
        cmd += ["--smoke"] if args.smoke else []
        cmd += [] if args.profile and not args.smoke else ["--no-profile"]
        cmd += ["--cache-dir", args.cache_dir] if args.cache_dir else []
        cmd += ["--skip", ",".join(args.skip)] if args.skip else []
        subprocess.run(cmd, env=child_env, check=True)
        return json.loads(out.read_text())


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------


def summarise(result: dict) -> None:
    """Ratios against the reference and the targets (in place)."""
    ref_step = result["reference"]["step"]["seed_steps_per_s"]
    ref_em = result["reference"]["em"]["per_seed_s"]
    pg = result["reference"].get("pgmpy") or {}
    for run in result["runs"]:
        for row in run["step"]:
            row["ratio_vs_numpy"] = row["seed_steps_per_s"] / ref_step
            # A seed-step makes one decision and more (act, observe, four C_S tests, IP_HV).
            row["ratio_vs_pgmpy"] = (row["seed_steps_per_s"] / pg["decisions_per_s"]
                                     if "decisions_per_s" in pg else None)
        lit = result["reference"]["em"].get("literal")
        for row in run["em"]:
            row["ratio_vs_numpy"] = ref_em / row["per_seed_s"]
            row["ratio_vs_literal"] = lit["per_seed_s"] / row["per_seed_s"] if lit else None
    targets = {}
    for run in result["runs"]:
        at = {(r["n_seeds"], r.get("layout", "vmap")): r for r in run["step"]}
        # The layout of run_phase2 (blocked) when it was measured.
        layout = "blocked" if any(k[1] == "blocked" for k in at) else "vmap"
        row = at.get((4096, layout))
        em_at = {r["layout"]: r for r in run["em"]}
        em_row = em_at.get(layout, next(iter(em_at.values()), None))
        values = {
            "step_seed_steps_per_s_4096": row["seed_steps_per_s"] if row else None,
            "step_ratio_vs_numpy_4096": row["ratio_vs_numpy"] if row else None,
            "pipeline_compile_s": run["pipeline"]["lower_compile_s"] if run["pipeline"] else None,
            "em_ratio_vs_numpy": em_row["ratio_vs_numpy"] if em_row else None,
        }
        targets[run["isa"]] = {}
        for key, target in TARGETS.items():
            v = values[key]
            ok = None if v is None else (v < target if key == "pipeline_compile_s" else v >= target)
            targets[run["isa"]][key] = {"target": target, "value": v, "reached": ok}
        targets[run["isa"]]["step_layout"] = layout
        targets[run["isa"]]["step_ratio_vs_pgmpy_4096"] = row.get("ratio_vs_pgmpy") if row else None
    result["targets"] = targets


def _target_text(key: str, t: dict) -> str:
    value = "-" if t["value"] is None else f"{t['value']:.4g}"
    verdict = {True: "reached", False: "NOT reached", None: "not measured"}[t["reached"]]
    return f"{key} {value} (target {t['target']:g}: {verdict})"


def print_tables(result: dict) -> None:
    s = result["settings"]
    print()
    print(f"Phase-2 step (rollout of t_max={s['t_max']}, HV active, full mask, one model per "
          f"seed), {result['machine']['device']}")
    print(f"{'ISA':22s} {'layout':8s} {'n_seeds':>8s} {'compile s':>10s} {'median s':>10s} "
          f"{'seed-steps/s':>14s} {'x NumPy':>9s} {'peak RSS MiB':>13s}")
    for run in result["runs"]:
        for r in run["step"]:
            print(f"{run['isa']:22s} {r.get('layout', 'vmap'):8s} {r['n_seeds']:8d} "
                  f"{r['lower_s'] + r['compile_s']:10.2f} "
                  f"{r['median_s']:10.4f} {r['seed_steps_per_s']:14.0f} {r['ratio_vs_numpy']:9.1f} "
                  f"{r['peak_rss_mb']:13.0f}")
    st = result["reference"]["step"]
    print(f"{'NumPy reference':22s} {'loop':8s} {st['n_seeds']:8d} {'-':>10s} {st['wall_s']:10.2f} "
          f"{st['seed_steps_per_s']:14.0f} {1.0:9.1f}")
    pg = result["reference"].get("pgmpy") or {}
    if "decisions_per_s" in pg:
        print(f"{'pgmpy decision':22s} {'loop':8s} {pg['n_decisions']:8d} {'-':>10s} "
              f"{pg['median_s']:10.4f} {pg['decisions_per_s']:14.0f} "
              f"{pg['decisions_per_s'] / st['seed_steps_per_s']:9.2f}   (decisions/s: one VE query, "
              "MEU over 55 actions, C_U; benchmarks/pgmpy_decision.py)")
    else:
        print(f"pgmpy: {pg.get('skipped', 'not run')}")
    print()
    e = result["reference"]["em"]
    if result["runs"][0]["em"]:
        em0 = result["runs"][0]["em"][0]
        print(f"EM (hard, full mask): {em0['n_seeds']} seeds x {em0['n_transitions']} transitions")
        print(f"{'ISA':22s} {'layout':8s} {'compile s':>10s} {'median s':>10s} {'us/seed':>10s} "
              f"{'x NumPy':>9s} {'x literal':>10s} {'max iters':>10s}")
        for run in result["runs"]:
            for r in run["em"]:
                lit = "-" if r["ratio_vs_literal"] is None else f"{r['ratio_vs_literal']:.1f}"
                print(f"{run['isa']:22s} {r['layout']:8s} {r['compile_s']:10.2f} {r['median_s']:10.4f} "
                      f"{r['per_seed_s'] * 1e6:10.1f} {r['ratio_vs_numpy']:9.2f} {lit:>10s} "
                      f"{r['iterations_max']:10d}")
        print(f"{'NumPy Algorithm 1':22s} {'loop':8s} {'-':>10s} {e['extrapolated_s']:10.2f} "
              f"{e['per_seed_s'] * 1e6:10.1f} {1.0:9.2f} {'':>10s}  (on {e['n_seeds']} seeds, "
              "extrapolated)")
        if e.get("literal"):
            lit = e["literal"]
            print(f"{'literal Algorithm 1':22s} {'loop':8s} {'-':>10s} "
                  f"{lit['per_seed_s'] * em0['n_seeds']:10.2f} {lit['per_seed_s'] * 1e6:10.1f} "
                  f"{e['per_seed_s'] / lit['per_seed_s']:9.2f} {1.0:10.1f}  (numpy_reference.fit_hard, "
                  f"on {lit['n_seeds']} seed(s), extrapolated)")
        print()
    if any(r["pipeline"] for r in result["runs"]):
        print("Phase-2 pipeline (batching.make_batched_epoch, default config)")
    for run in (r for r in result["runs"] if r["pipeline"]):
        p = run["pipeline"]
        print(f"{run['isa']:22s} lower {p['lower_s']:.2f} s + compile {p['compile_s']:.2f} s = "
              f"{p['lower_compile_s']:.2f} s; first call {p['first_call_s']:.2f} s, "
              f"second call {p['second_call_s']:.2f} s ({p['n_seeds']} seeds)")
    for run in result["runs"]:
        if run.get("profile"):
            parts = run["profile"]["parts"]
            print(f"profile {run['isa']} (n={run['profile']['n_seeds']}), us/seed-step: "
                  + ", ".join(f"{k} {v['us_per_seed_step']:.3f}" for k, v in parts.items()))
    print()
    for isa, ts in result["targets"].items():
        print(f"targets, {isa} (step: {ts['step_layout']} layout): " + "; ".join(
            _target_text(k, v) for k, v in ts.items() if k not in ("step_layout", "step_ratio_vs_pgmpy_4096")))
        if ts.get("step_ratio_vs_pgmpy_4096") is not None:
            print(f"  engine seed-steps/s at 4,096 seeds / pgmpy decisions/s: "
                  f"{ts['step_ratio_vs_pgmpy_4096']:,.0f}x")
    m = result["machine"]
    print(f"peak RSS {result['peak_rss_mb']:.0f} MiB; load average {m['loadavg_start']} -> "
          f"{m['loadavg_end']}; wall {result['wall_s']:.0f} s")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--smoke", action="store_true", help="tiny sizes, 1 repetition (for the tests)")
    p.add_argument("--sizes", default=None,
                   help="comma-separated n_seeds (default 256,1024,4096,16384)")
    p.add_argument("--reps", type=int, default=None, help="timed repetitions (default 5)")
    p.add_argument("--t-max", type=int, default=None, help="steps per epoch (default 100)")
    p.add_argument("--ref-seeds", type=int, default=None,
                   help="seeds of the NumPy step (default 8)")
    p.add_argument("--em-seeds", type=int, default=None, help="EM batch (default 4096)")
    p.add_argument("--em-ref-seeds", type=int, default=None,
                   help="seeds of the NumPy EM (default 128)")
    p.add_argument("--em-literal-seeds", type=int, default=None,
                   help="seeds of the literal pure-Python EM "
                        "(acslwl_jax.reference.numpy_reference.fit_hard; default 1)")
    p.add_argument("--pgmpy-decisions", type=int, default=None,
                   help="decisions timed with pgmpy (benchmarks/pgmpy_decision.py, the [bench] "
                        "extra; default 20, smoke 1; 0 = skip)")
    p.add_argument("--pipeline-seeds", type=int, default=None,
                   help="n_seeds of the pipeline (default 1024)")
    p.add_argument("--profile-seeds", type=int, default=None,
                   help="n_seeds of the profile of the step's parts (default 4096)")
    p.add_argument("--no-profile", dest="profile", action="store_false",
                   help="skip the profile (its JSON field is then null)")
    p.add_argument("--cache-dir", default=None,
                   help="use JAX's persistent compilation cache in this folder (compile times are "
                        "then not real compiles; for the smoke test)")
    p.add_argument("--isa", choices=("both", "pinned"), default="both",
                   help="both: also the ACSLWL_DETERMINISTIC=0 row (subprocess); pinned: only this "
                        "process (e.g. on a GPU, where the CPU ISA does not matter)")
    p.add_argument("--layouts", default=None,
                   help="step layouts: vmap (jit(vmap(rollout))) and/or blocked (the engine's "
                        "batching.blocked, as run_phase2); default both, smoke: blocked")
    p.add_argument("--skip", default="",
                   help="comma-separated parts to leave out: step, em, pipeline, profile "
                        "(their JSON fields are then [] or null)")
    p.add_argument("--out", default=str(HERE / "results" / "throughput.json"))
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    small = args.smoke
    defaults = dict(sizes="32" if small else "256,1024,4096,16384", reps=1 if small else 5,
                    t_max=10 if small else 100, ref_seeds=1 if small else 8,
                    em_seeds=32 if small else 4096, em_ref_seeds=2 if small else 128,
                    em_literal_seeds=1, pipeline_seeds=32 if small else 1024,
                    pgmpy_decisions=1 if small else 20,
                    profile_seeds=32 if small else 4096)
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.sizes = [int(s) for s in str(args.sizes).split(",") if s]
    args.skip = [part for part in args.skip.split(",") if part]
    if args.layouts is None:
        args.layouts = layouts()[-1:] if small else layouts()
    else:
        args.layouts = [name for name in args.layouts.split(",") if name]
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.cache_dir:
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    isa_label = ("default ISA (unpinned)" if os.environ.get("ACSLWL_DETERMINISTIC", "1") == "0"
                 else "AVX (pinned)") if jax.default_backend() == "cpu" else jax.default_backend()
    if args.child:
        run, _ = engine_run(args, isa_label)
        out.write_text(json.dumps(run, indent=1))
        return run
    t_start = time.perf_counter()
    result = {"schema": SCHEMA, "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
              "smoke": args.smoke, "machine": machine_info(),
              "settings": {"sizes": args.sizes, "reps": args.reps, "t_max": args.t_max,
                           "ref_seeds": args.ref_seeds, "em_seeds": args.em_seeds,
                           "em_ref_seeds": args.em_ref_seeds, "pipeline_seeds": args.pipeline_seeds,
                           "profile_seeds": args.profile_seeds if args.profile else None,
                           "layouts": args.layouts, "skip": args.skip,
                           "compilation_cache": args.cache_dir,
                           "model": "paper prior + active HV (P(HV=1|x) in [0.1, 0.9], full mask), "
                                    "one copy per seed", "dtype": "float32"}}
    result["runs"] = [{}]
    result["complete"] = False

    def checkpoint():  # the partial JSON, in case the run is cut short (e.g. by a timeout)
        result["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
        out.write_text(json.dumps(result, indent=1))

    run, data = engine_run(args, isa_label, result["runs"][0], checkpoint)
    checkpoint()
    print("NumPy reference", flush=True)
    result["reference"] = {
        "step": bench_reference_step(args.ref_seeds, args.t_max),
        "em": bench_reference_em(data, min(args.em_ref_seeds, args.em_seeds),
                                 args.em_literal_seeds),
    }
    result["reference"]["pgmpy"] = bench_pgmpy(args.pgmpy_decisions)
    checkpoint()
    if args.isa == "both" and jax.default_backend() == "cpu":
        result["runs"].append(unpinned_run(args))
    result["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    result["peak_rss_mb"] = max([peak_rss_mb()] + [r["peak_rss_mb"] for r in result["runs"]])
    result["wall_s"] = time.perf_counter() - t_start
    summarise(result)
    result["complete"] = True
    out.write_text(json.dumps(result, indent=1))
    print_tables(result)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
