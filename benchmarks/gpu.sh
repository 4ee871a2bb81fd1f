#!/usr/bin/env bash
# The XLA engine's simulate_metrics throughput on an accelerator, 1e4 / 1e5 / 1e6 cars, passive and PSMC,
# float32, 2 s of ISO 8608 road streamed inside the rollout at dt = 1 ms (python3 -m benchmarks gpu).
#
#   bash benchmarks/gpu.sh                  # on the accelerator machine (jax with CUDA installed there)
#   GPU_SH_QUICK=1 bash benchmarks/gpu.sh   # 64 and 256 cars x 0.2 s: checks that it runs, on any machine
#   bash benchmarks/gpu.sh --batches 10000 100000 --results-dir /tmp/r   # other options of `gpu`
#
# Hard limit: GPU_SH_LIMIT seconds in all (default 270: with the start, under 5 minutes), through timeout(1); the
# measurements get GPU_SH_LIMIT - 50 s and skip a configuration that would not fit (the JSON result,
# benchmarks/results/gpu-<stamp>.json, is rewritten after every configuration, so even a killed run
# keeps what it measured). Prints the table; `python3 -m benchmarks report` puts it into RESULTS.md.
set -euo pipefail
cd "$(dirname "$0")/.."

limit=${GPU_SH_LIMIT:-270}
args=(--budget "$((limit - 50))")
if [[ "${GPU_SH_QUICK:-0}" != 0 ]]; then
    args+=(--quick)
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
python3 -c 'import jax; print("jax", jax.__version__, "backend", jax.default_backend(), jax.devices())'
status=0
timeout -k 10 "$limit" python3 -m benchmarks gpu "${args[@]}" "$@" || status=$?
if [[ $status -eq 124 || $status -eq 137 ]]; then
    echo "gpu.sh: stopped at the ${limit} s limit; the JSON result holds the configurations measured" >&2
fi
exit "$status"
