#!/usr/bin/env bash
# Throughput benchmark on a GPU (< 5 min; installs nothing: needs a jax with a CUDA backend).
#
#   python3 -m pip install -e ".[cuda,bench]"   # once: JAX's CUDA 12 wheels (+ pgmpy)
#   bash benchmarks/gpu.sh            # JSON into $OUT if set, else benchmarks/results/
#
# 1. the step loop with jit(vmap(rollout)) up to 65,536 seeds, EM (4,096 seeds), the phase-2
#    pipeline compile and the profile of the step's parts: throughput_gpu.json;
# 2. the engine's blocked layout (experiment.blocked: lax.map over blocks of 32 vmapped seeds,
#    what run_phase2 uses) at 4,096 seeds, step and EM, for comparison:
#    throughput_gpu_blocked.json.
# Each JSON is rewritten after every part ("complete": false until the end), so a run cut short
# by its timeout still leaves what it measured.
# The NumPy reference runs on the host CPU in both. The CPU ISA pin of acslwl_jax does not apply
# to a GPU, so only the pinned row is run (--isa pinned).
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-benchmarks/results}"
mkdir -p "$out"

python3 - <<'EOF'
import jax
print("jax", jax.__version__, "devices", jax.devices())
if jax.default_backend() != "gpu":
    print("WARNING: no GPU backend; the numbers below are not GPU numbers")
EOF
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true

# SIZES / SMALL: override the sizes (e.g. SIZES=256 SMALL=256 for a dry run on a CPU).
sizes="${SIZES:-1024,4096,16384,65536}"
small="${SMALL:-4096}"

timeout 200 python3 benchmarks/throughput.py --isa pinned --layouts vmap \
  --sizes "$sizes" --reps 5 --em-seeds "$small" --pipeline-seeds 1024 \
  --profile-seeds "$small" --pgmpy-decisions 5 --out "$out/throughput_gpu.json"

timeout 80 python3 benchmarks/throughput.py --isa pinned --layouts blocked --sizes "$small" \
  --reps 3 --em-seeds "$small" --skip pipeline,profile --ref-seeds 2 --em-ref-seeds 4 --pgmpy-decisions 0 \
  --out "$out/throughput_gpu_blocked.json" || echo "blocked-layout run did not finish in time"
