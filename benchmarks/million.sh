#!/usr/bin/env bash
# The million-seed run of docs/performance.md ("Memory: a million seeds"): the default experiment
# with experiment.chunk_size=8192 (streaming outputs), its wall time and peak RSS.
#
#   bash benchmarks/million.sh                     # 1,000,000 seeds (hours on 2 cores; needs ~40 GB disk)
#   N=65536 bash benchmarks/million.sh             # a small version, to extrapolate
#   N=16384 CHUNK=8192 OUT=/tmp/m bash benchmarks/million.sh
#
# Writes the run directory into $OUT/run (default benchmarks/results/million-$N) and
# $OUT/million.json: n_seeds, chunk_size, wall_s, peak_rss_mb (GNU time's maximum resident set
# size), exit status, the run's phase-2 seed-steps/s and its disk size. Run it on a quiet machine
# (`nice -n 10` if it is shared: the wall time then measures the share it got).
set -euo pipefail
cd "$(dirname "$0")/.."
n="${N:-1000000}"
chunk="${CHUNK:-8192}"
out="${OUT:-benchmarks/results/million-$n}"
mkdir -p "$out"
rm -rf "$out/run"
log="$out/time.log"
start=$(date +%s.%N)
set +e
/usr/bin/time -v python3 -m acslwl_jax.cli experiment.n_seeds="$n" experiment.chunk_size="$chunk" \
  output.dir="$out/run" output.progress=false 2> >(tee "$log" >&2)
status=$?
set -e
end=$(date +%s.%N)
python3 - "$out" "$n" "$chunk" "$status" "$start" "$end" <<'PY'
import json, pathlib, re, subprocess, sys
out, n, chunk, status, start, end = sys.argv[1:]
log = (pathlib.Path(out) / "time.log").read_text()
m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", log)
run = pathlib.Path(out) / "run"
info = json.loads((run / "run.json").read_text()) if (run / "run.json").is_file() else {}
du = subprocess.run(["du", "-sm", str(run)], capture_output=True, text=True).stdout.split()
res = {"n_seeds": int(n), "chunk_size": int(chunk), "exit_status": int(status),
       "wall_s": float(end) - float(start), "peak_rss_mb": int(m.group(1)) / 1024 if m else None,
       "phase2_wall_s": info.get("phase2_wall_s"), "seed_steps_per_s": info.get("seed_steps_per_s"),
       "disk_mb": int(du[0]) if du else None}
(pathlib.Path(out) / "million.json").write_text(json.dumps(res, indent=1))
print(json.dumps(res))
PY
