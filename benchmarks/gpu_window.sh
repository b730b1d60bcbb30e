#!/usr/bin/env bash
# The GPU window: one command that brings back every headline number in under 9 minutes on
# one H100/H200 (docs/gpu.md). Steps in order of value, each its own process writing its own
# JSON under OUT as soon as it has it (benchmarks/gpu_window.py):
#   1 env          versions, GPU name, memory, clocks
#   2 oft_eager    OFT-7B eager bf16, all 32 layers: full vs TEAM (paper budget + 4 presets) vs every peer
#   3 oft_graphs   CUDA graphs (compile mode reduce-overhead): full and TEAM vs eager
#   4 oft_compile  the default compile mode: full and TEAM vs eager
#   5 pi0          pi0 full vs TEAM
#   6 openvla      OpenVLA prefill + decode
# then summary.md / summary.json (one table). Each step's budget comes from the time left
# ($SECONDS against --budget), capped per step; a step that fails or times out leaves its
# JSON (status failed / timeout / terminated, the rounds it finished) and the next runs.
# SIGTERM/SIGINT to this script: the running step is stopped, the summary still written.
#
#   bash benchmarks/gpu_window.sh [--device cuda] [--config full] [--out DIR] [--budget 540]
#   bash benchmarks/gpu_window.sh --device cpu --config tiny --out /tmp/w   # the CPU dry run
#
# Environment: PYTHON (default python3, or .venv/bin/python when DEVICE is cpu and it exists),
# REPEATS / WARMUP (timed / untimed rounds: 20 / 3 full, 3 / 1 tiny), COMPILE_REPEATS,
# COMPILE_BACKEND (inductor on a GPU, eager on a CPU), STEPS (a subset, in order), CAP_SCALE
# (an integer multiplying every step's cap: a slow or loaded CPU; the dry run uses 4).
# Carried wheels: .whl/*.whl (e.g. simplejpeg, absent from the GPU image) are installed into
# a temporary --target folder first if simplejpeg is missing (docs/gpu.md).
set -u
cd "$(dirname "$0")/.."

DEVICE=cuda CONFIG=full OUT_DIR=${OUT:-results/gpu_window} BUDGET=540
while [[ $# -gt 0 ]]; do
    case "$1" in
        --device) DEVICE=$2; shift 2 ;;
        --config) CONFIG=$2; shift 2 ;;
        --out) OUT_DIR=$2; shift 2 ;;
        --budget) BUDGET=$2; shift 2 ;;
        *) echo "gpu_window.sh: unknown argument $1 (expected --device, --config, --out, --budget)" >&2; exit 2 ;;
    esac
done
if [[ -z "${PYTHON:-}" ]]; then
    if [[ "$DEVICE" == cpu && -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$OUT_DIR"
LOG="$OUT_DIR/window.log"
: > "$LOG"
say() { echo "gpu_window.sh [$SECONDS s] $*" | tee -a "$LOG"; }

if ! "$PYTHON" -c "import simplejpeg" 2>/dev/null; then
    if compgen -G ".whl/*.whl" > /dev/null; then
        SITE=$(mktemp -d /tmp/gpu_window_site.XXXX)
        if "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" .whl/*.whl; then
            export PYTHONPATH="$PYTHONPATH:$SITE"
            say "installed the carried wheels: $(ls .whl | tr '\n' ' ')"
        fi
    else
        say "simplejpeg missing and no .whl/ carried: the OFT steps' LIBERO JPEG round trip will fail (docs/gpu.md)"
    fi
fi

STEP_NAMES=(env oft_eager oft_graphs oft_compile pi0 openvla)
declare -A CAP=([env]=30 [oft_eager]=150 [oft_graphs]=170 [oft_compile]=110 [pi0]=80 [openvla]=60)
declare -A LEAST=([env]=5 [oft_eager]=30 [oft_graphs]=40 [oft_compile]=30 [pi0]=20 [openvla]=20)
SUMMARY_S=15
WANTED=${STEPS:-${STEP_NAMES[*]}}
BACKEND_ARGS=()
if [[ -n "${COMPILE_BACKEND:-}" ]]; then BACKEND_ARGS=(--backend "$COMPILE_BACKEND"); fi

child=
stop() {
    say "stopped by a signal: ending the running step, writing the summary"
    if [[ -n "$child" ]]; then kill -TERM "$child" 2>/dev/null; wait "$child" 2>/dev/null; fi
    "$PYTHON" benchmarks/gpu_window.py summary --out "$OUT_DIR" | tee -a "$LOG"
    exit 143
}
trap stop TERM INT

say "device $DEVICE, config $CONFIG, budget $BUDGET s, python $PYTHON, out $OUT_DIR"
for step in "${STEP_NAMES[@]}"; do
    [[ " $WANTED " == *" $step "* ]] || continue
    left=$(( BUDGET - SECONDS - SUMMARY_S ))
    budget=$(( ${CAP[$step]} * ${CAP_SCALE:-1} ))
    (( left < budget )) && budget=$left
    if (( budget < ${LEAST[$step]} )); then
        say "$step: skipped ($left s left, it needs ${LEAST[$step]})"
        "$PYTHON" benchmarks/gpu_window.py mark --out "$OUT_DIR" --mark-step "$step" --status "skipped: no time left"
        continue
    fi
    say "$step: start (budget $budget s)"
    timeout -s TERM -k 10 "$budget" "$PYTHON" benchmarks/gpu_window.py "$step" --out "$OUT_DIR" --device "$DEVICE" \
        --config "$CONFIG" --deadline-s $(( budget * 3 / 4 )) "${BACKEND_ARGS[@]}" >> "$LOG" 2>&1 &
    child=$!
    wait "$child"
    rc=$?
    child=
    case $rc in
        0) status=ok ;;
        124|137|143) status="timeout after $budget s" ;;
        *) status="failed (exit $rc)" ;;
    esac
    "$PYTHON" benchmarks/gpu_window.py mark --out "$OUT_DIR" --mark-step "$step" --status "$status"
    say "$step: $status"
done
"$PYTHON" benchmarks/gpu_window.py summary --out "$OUT_DIR" | tee -a "$LOG"
say "done: $(ls "$OUT_DIR" | tr '\n' ' ')"
