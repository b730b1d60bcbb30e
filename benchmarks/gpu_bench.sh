#!/usr/bin/env bash
# The full 7B comparison on one CUDA GPU, in one call, in under 8 minutes:
#   `team-vla bench` at the real OpenVLA-OFT 7B shape (random weights: the speed is real),
#   bfloat16, CUDA-event timing after warm-up rounds, the full model as the same-run baseline,
#   every TEAM preset + the paper budget + every competing method at its default; then the
#   FLOPs report. Writes bench.md / bench.json / figure5_final_tokens.png, gpu.txt and
#   flops.json under OUT (default results/gpu_bench, or $OUT when set, as on the lent machines).
#
#   bash benchmarks/gpu_bench.sh [OUT]
#
# Knobs (environment): PYTHON (default .venv/bin/python, else python3), REPEATS (20),
# WARMUP (3), METHODS (all), DEVICE (cuda), CONFIG (full), BUDGET_S (420: the bench's own
# time limit), FLOPS_REPORT (1; 0 skips the 12 s FLOPs report). DEVICE=cpu CONFIG=tiny
# runs the same code path on a CPU (tests/test_bench.py does): only the CUDA-event timer
# itself needs a GPU (its code is tested with a stand-in event class).
set -euo pipefail
cd "$(dirname "$0")/.."

OUT_DIR=${1:-${OUT:-results/gpu_bench}}
if [[ -z "${PYTHON:-}" ]]; then
    if [[ -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
DEVICE=${DEVICE:-cuda}
CONFIG=${CONFIG:-full}
REPEATS=${REPEATS:-20}
WARMUP=${WARMUP:-3}
BUDGET_S=${BUDGET_S:-420}
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$OUT_DIR"

"$PYTHON" - <<'EOF'
import importlib.util, sys
missing = [m for m in ("torch", "timm", "numpy", "matplotlib", "team_vla") if importlib.util.find_spec(m) is None]
if missing:
    sys.exit(f"gpu_bench.sh: missing Python packages: {', '.join(missing)} (install the project: pip install -e .)")
EOF

if [[ "$DEVICE" == cuda* ]]; then
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT_DIR/gpu.txt"
else
    echo "device $DEVICE (no GPU query)" | tee "$OUT_DIR/gpu.txt"
fi

args=(bench --config "$CONFIG" --device "$DEVICE" --repeats "$REPEATS" --warmup "$WARMUP" --out "$OUT_DIR")
if [[ -n "${METHODS:-}" ]]; then args+=(--methods "$METHODS"); fi
if [[ "$CONFIG" == full ]]; then args+=(--dtype bfloat16); fi
start=$(date +%s)
timeout "$BUDGET_S" "$PYTHON" -m team_vla.cli "${args[@]}"
echo "gpu_bench.sh: bench took $(( $(date +%s) - start )) s" | tee -a "$OUT_DIR/gpu.txt"

if [[ "${FLOPS_REPORT:-1}" == 1 ]]; then
    "$PYTHON" benchmarks/flops_report.py --json "$OUT_DIR/flops.json" > "$OUT_DIR/flops.txt"
fi
echo "gpu_bench.sh: wrote $OUT_DIR/bench.md, bench.json, figure5_final_tokens.png, gpu.txt (+ flops.json)"
