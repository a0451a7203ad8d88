"""Where the first call of a cold default run spends its time: tracing, lowering, XLA's HLO passes, LLVM.

Runs the default experiment at ``--seeds`` seeds through the Python API (``acslwl_jax.run``, what
``acslwl-run`` runs; the CLI's logging configuration would silence XLA's timers) in a subprocess
with the compilation cache off (``ACSLWL_CACHE_DIR=off``), JAX's compile log (``JAX_LOG_COMPILES=1``:
tracing and jaxpr-to-MLIR times per jitted function) and XLA's CPU compiler timers
(``TF_CPP_VMODULE=cpu_compiler=1``: the HLO passes and the LLVM backend per module), and prints per
function the four stages and their sum, with the run's ``first_call_s`` (the epoch's first call:
its compile and one execution) and the CPU time of the whole process against its wall time (XLA
compiles a module on several threads)::

    python benchmarks/compile_split.py                 # 256 seeds, JSON on stdout
    python benchmarks/compile_split.py --seeds 1024 --out compile.json
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import re
import resource
import subprocess
import sys
import time

_TRACE = re.compile(r"Finished tracing (\S+) for jit in ([\d.e-]+) sec")
_MLIR = re.compile(r"Finished jaxpr to MLIR module conversion jit\((\S+)\) in ([\d.e-]+) sec")
_PASSES = re.compile(r"Running HLO passes on \[jit_(\S+)\] for CPU time: .*?\((\d+) us\)")
_LLVM = re.compile(r"Compiling \[jit_(\S+)\] for CPU using JIT time: .*?\((\d+) us\)")


_PREFIX = re.compile(r"^WARNING:\S+ [\d:,]+:\S+: ")  # JAX's own handler repeats each message with this


def parse(log: str) -> dict:
    """Seconds per jitted function and stage (``trace``, ``mlir``, ``hlo_passes``, ``llvm``) from the logs
    (a message JAX's logging prints twice, once with its ``WARNING:...:`` prefix, counts once)."""
    lines, last = [], None
    for line in log.splitlines():
        msg = _PREFIX.sub("", line)
        if msg != last:
            lines.append(msg)
        last = msg
    text = "\n".join(lines)
    out: dict = collections.defaultdict(lambda: collections.Counter())
    for rx, stage, scale in ((_TRACE, "trace", 1.0), (_MLIR, "mlir", 1.0), (_PASSES, "hlo_passes", 1e-6),
                             (_LLVM, "llvm", 1e-6)):
        for m in rx.finditer(text):
            out[m.group(1)][stage] += float(m.group(2)) * scale
    return {k: dict(v, total=sum(v.values())) for k, v in out.items()}


_RUN = """
import json, sys
import acslwl_jax
result = acslwl_jax.run(overrides=[f"experiment.n_seeds={int(sys.argv[1])}"])
print("COMPILE_SPLIT_INFO " + json.dumps({"first_call_s": result.info.get("first_call_s")}))
"""


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=256)
    p.add_argument("--top", type=int, default=6, help="functions listed by total time")
    p.add_argument("--out", default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    env = dict(os.environ, ACSLWL_CACHE_DIR="off", JAX_LOG_COMPILES="1", TF_CPP_MIN_LOG_LEVEL="0",
               TF_CPP_VMODULE="cpu_compiler=1")
    t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run([sys.executable, "-c", _RUN, str(args.seeds)], env=env, capture_output=True, text=True)
    wall, c1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"compile_split: the run failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    info = [line for line in proc.stdout.splitlines() if line.startswith("COMPILE_SPLIT_INFO ")]
    runinfo = json.loads(info[-1].split(" ", 1)[1]) if info else {}
    per_fn = parse(proc.stdout + "\n" + proc.stderr)
    top = dict(sorted(per_fn.items(), key=lambda kv: -kv[1]["total"])[:args.top])
    stages = ("trace", "mlir", "hlo_passes", "llvm")
    out = {"n_seeds": args.seeds, "process_wall_s": wall,
           "process_cpu_s": (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime),
           "first_call_s": runinfo.get("first_call_s"),
           "all_functions": {s: sum(v.get(s, 0.0) for v in per_fn.values()) for s in stages},
           "n_functions": len(per_fn), "top": {k: {s: round(v.get(s, 0.0), 3) for s in (*stages, "total")}
                                               for k, v in top.items()}}
    print(json.dumps(out, indent=1))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
