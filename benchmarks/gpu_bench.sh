#!/usr/bin/env bash
# For a GPU window use benchmarks/gpu_window.sh (docs/gpu.md): every step its own process and
# JSON, budgets from the time left, CUDA graphs before the default mode, pi0 and OpenVLA too.
# This script stays for `team-vla bench`'s Markdown/Figure 5 output on a GPU.
#
# The full 7B comparison on one CUDA GPU, in one call, in under 8 minutes:
#   `team-vla bench` at the real OpenVLA-OFT 7B shape (random weights: the speed is real),
#   bfloat16, CUDA-event timing after warm-up rounds, the full model as the same-run baseline,
#   every TEAM preset + the paper budget + every competing method at its default; then the
#   FLOPs report. Writes bench.md / bench.json / figure5_final_tokens.png, gpu.txt and
#   flops.json under OUT (default results/gpu_bench, or $OUT when set, as on the lent machines).
#
#   bash benchmarks/gpu_bench.sh [OUT]
#
# Then the compiled forward (benchmarks/compiled_check.py): for each COMPILE_MODES entry
# (default, max-autotune, reduce-overhead = CUDA graphs) full and TEAM compiled vs the same
# model eager, interleaved, the first (compiling) query apart, steady-state recompiles counted,
# and one compiled TEAM forward with every graph call under
# torch.cuda.set_sync_debug_mode("error") (no sync inside a graph; the ones outside counted).
# Writes compiled.json / compiled.txt.
#
# Knobs (environment): PYTHON (default .venv/bin/python, else python3), REPEATS (20),
# WARMUP (3), METHODS (all), DEVICE (cuda), CONFIG (full), BUDGET_S (300: the bench's own
# time limit), FLOPS_REPORT (1; 0 skips the 12 s FLOPs report), SKIP_BENCH (0; 1 runs the
# compiled part only), COMPILE_MODES (reduce-overhead,default; empty skips it),
# COMPILE_BACKEND (inductor; "eager" traces only: the CPU smoke), COMPILE_REPEATS (10),
# COMPILE_BUDGET_S (240; with BUDGET_S under the device's 600 s a command). DEVICE=cpu CONFIG=tiny runs the same code path on a CPU
# (tests/test_bench.py does): only the CUDA-event timer and the sync debug mode need a GPU
# (the timer's code is tested with a stand-in event class; on a CPU the check counts the
# device reads inside and outside the graph calls instead).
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
BUDGET_S=${BUDGET_S:-300}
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
if [[ "${SKIP_BENCH:-0}" != 1 ]]; then
    start=$(date +%s)
    timeout "$BUDGET_S" "$PYTHON" -m team_vla.cli "${args[@]}"
    echo "gpu_bench.sh: bench took $(( $(date +%s) - start )) s" | tee -a "$OUT_DIR/gpu.txt"
fi

# CUDA graphs first (a cold max-autotune compile would eat the budget), then the default mode
COMPILE_MODES=${COMPILE_MODES-reduce-overhead,default}
if [[ -n "$COMPILE_MODES" ]]; then
    cargs=(--config "$CONFIG" --device "$DEVICE" --modes "$COMPILE_MODES" --backend "${COMPILE_BACKEND:-inductor}"
           --repeats "${COMPILE_REPEATS:-10}" --json "$OUT_DIR/compiled.json")
    if [[ "$CONFIG" == full ]]; then cargs+=(--dtype bfloat16); fi
    start=$(date +%s)
    timeout "${COMPILE_BUDGET_S:-240}" "$PYTHON" benchmarks/compiled_check.py "${cargs[@]}" | tee "$OUT_DIR/compiled.txt"
    echo "gpu_bench.sh: compiled check took $(( $(date +%s) - start )) s" | tee -a "$OUT_DIR/gpu.txt"
fi

if [[ "${FLOPS_REPORT:-1}" == 1 ]]; then
    "$PYTHON" benchmarks/flops_report.py --json "$OUT_DIR/flops.json" > "$OUT_DIR/flops.txt"
fi
echo "gpu_bench.sh: wrote $OUT_DIR/bench.md, bench.json, figure5_final_tokens.png, gpu.txt (+ flops.json, compiled.json)"
