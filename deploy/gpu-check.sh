#!/usr/bin/env bash
# On a CUDA machine: the CUDA runs of the equivalence tests (tests/test_agent.py: the update's
# gradients against autograd of the losses, compiled against eager; tests/test_fused.py: the fused
# group against separate agents), then `avtd-dist bench gpu`
# in float32 with torch.compile and in TF32. Each part's output goes to OUT_DIR (default gpu-check/);
# the exit status is 0 only if every part passed and no test was skipped, 2 if there is no CUDA device.
# Needs a python3 with torch (a CUDA build, with its Triton), numpy, tqdm, pytest and pytest-timeout,
# gymnasium[mujoco] for the env-step part of the projection, and a C compiler with the Python headers
# (Triton builds its launcher with them; without them torch.compile fails). The package itself is
# read from this checkout.
#   usage: deploy/gpu-check.sh [OUT_DIR]      (PYTHON=... to pick the interpreter)
set -uo pipefail
out=$(realpath -m -- "${1:-gpu-check}") || exit 2
py=${PYTHON:-python3}
case $py in */*) py=$(realpath -s -- "$py") || exit 2 ;; esac  # A relative path is the caller's (links kept).
cd "$(dirname "$0")/.." || exit 2
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 MUJOCO_GL="${MUJOCO_GL:-egl}"
"$py" -c "import sys, torch
if not torch.cuda.is_available():
    sys.exit(f'gpu-check: no CUDA device here (torch {torch.__version__})')
print('gpu-check:', torch.__version__, torch.cuda.get_device_name())" || exit 2
mkdir -p "$out" || exit 2
rc=0
"$py" -m pytest -q -rs -p no:cacheprovider -k cuda tests/test_agent.py tests/test_fused.py \
    2>&1 | tee "$out/tests.txt" || rc=1
if grep -q "skipped" "$out/tests.txt"; then echo "gpu-check: a CUDA test was skipped" >&2; rc=1; fi
"$py" -m avtd_dist.cli bench gpu --compile 2>&1 | tee "$out/bench.txt" || rc=1
"$py" -m avtd_dist.cli bench gpu --matmul-precision high 2>&1 | tee "$out/bench-tf32.txt" || rc=1
exit $rc
