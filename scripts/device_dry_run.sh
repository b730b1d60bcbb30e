#!/usr/bin/env bash
# The GPU machines' image, dry-run on the CPU (issue 27): a second environment made from
# registry packages matching the image, running the very same window command
# (benchmarks/gpu_window.sh) on the tiny config, on the CPU, to the end; every step must end
# "ok". Run by .ci/run after the other passes.
#
#   bash scripts/device_dry_run.sh [OUT]        # default results/device_dry_run
#
# The image (docs/gpu.md): Python 3.12.3, torch 2.11.0+cu130, torchvision 0.26.0, numpy 2.5.2,
# transformers 5.17.0, timm; no simplejpeg, LIBERO, FastAPI or Ray; the project runs from
# source (PYTHONPATH=src). Here: Python 3.12 (pyenv's 3.12.1), torch 2.11.0 and torchvision
# 0.26.0 from PyPI (its Linux build IS the image's +cu130 one, with its nvidia-* libraries:
# ~5 GB installed, ~4 min the first time; it runs on a CPU), transformers 5.17.0, numpy 2.4.6
# (the newest numpy 2 the index has; the image's 2.5.2 is not there), timm, tokenizers,
# safetensors, pillow; nothing else: simplejpeg travels as a wheel in .whl/, as on the GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/device_dry_run}
VENV=${DRY_RUN_VENV:-.venv-device}
start=$SECONDS
if [[ ! -x "$VENV/bin/python" ]]; then
    if command -v pyenv > /dev/null && PYENV_VERSION=3.12.1 python3.12 --version > /dev/null 2>&1; then
        PYENV_VERSION=3.12.1 python3.12 -m venv "$VENV"
    else
        python3.12 -m venv "$VENV"
    fi
fi
PIP="$VENV/bin/python -m pip"
$PIP install -q "torch==2.11.0" "torchvision==0.26.0" "numpy==2.4.6" "transformers==5.17.0" "timm>=1.0.20,<2" \
    "tokenizers>=0.20,<1" "safetensors>=0.4,<1" "pillow>=10,<14" "tqdm>=4.66,<5" "sentencepiece>=0.2,<1" \
    2>&1 | grep -v '^WARNING: Location' || true
for absent in simplejpeg libero fastapi ray robosuite; do  # as on the image: not there
    if "$VENV/bin/python" -c "import $absent" 2> /dev/null; then
        echo "device_dry_run.sh: $absent is installed in $VENV; the image has none" >&2
        exit 1
    fi
done
if ! compgen -G ".whl/simplejpeg-*cp312*.whl" > /dev/null; then  # what the GPU call carries
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        -d .whl "simplejpeg==1.9.0" 2>&1 | grep -v '^WARNING: Location' || true
fi
echo "device_dry_run.sh: environment ready in $(( SECONDS - start )) s"
rm -rf "$OUT"
window_start=$SECONDS
# the GPU's caps x 4 and a 30-minute budget: two shared cores are no H100 (it takes ~2 min idle)
# one OpenMP thread: on a shared, loaded machine two spin-waiting threads made the tiny forward
# ~20x slower (1-5 s instead of 0.1 s, measured here at load 14-90)
PYTHON="$VENV/bin/python" OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} CAP_SCALE=${CAP_SCALE:-4} \
    bash benchmarks/gpu_window.sh --device cpu --config tiny --out "$OUT" --budget "${DRY_RUN_BUDGET:-1800}"
"$VENV/bin/python" - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
env = json.loads((out / "env.json").read_text())["versions"]
assert env["python"].startswith("3.12") and env["torch"].startswith("2.11."), env
assert env["simplejpeg"] is not None, "the carried simplejpeg wheel was not installed (the venv has none: checked above)"
bad = {}
for step in ("env", "oft_eager", "oft_graphs", "oft_compile", "pi0", "openvla"):
    status = json.loads((out / f"{step}.json").read_text())["status"]
    if status != "ok":
        bad[step] = status
assert (out / "summary.md").is_file()
print(f"dry-run: {6 - len(bad)} passed, {len(bad)} failed")  # the window's steps
if bad:
    sys.exit(f"device dry run: steps not ok: {bad}")
print(f"device dry run: every step ok on Python {env['python']}, torch {env['torch']}, numpy {env['numpy']}, "
      f"transformers {env['transformers']}")
PY
echo "device_dry_run.sh: the window took $(( SECONDS - window_start )) s, $(( SECONDS - start )) s in all"
