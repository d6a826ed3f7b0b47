#!/usr/bin/env bash
# On a CUDA machine: the CUDA runs of the equivalence tests (the hand-written update against autograd,
# the fused group against separate agents, compiled against eager), then `bench gpu` in float32 with
# torch.compile and in TF32. Each part's output goes to OUT_DIR (default gpu-check/); the exit status
# is 0 only if every part passed. Needs a python3 with torch (a CUDA build), numpy, tqdm, pytest and
# pytest-timeout, and gymnasium[mujoco] for the env-step part of the projection; the package itself
# is read from this checkout.
#   usage: deploy/gpu-check.sh [OUT_DIR]      (PYTHON=... to pick the interpreter)
set -uo pipefail
out=$(realpath -m "${1:-gpu-check}")
py=${PYTHON:-python3}
cd "$(dirname "$0")/.." || exit 2
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1 MUJOCO_GL="${MUJOCO_GL:-egl}"
"$py" -c "import sys, torch
if not torch.cuda.is_available():
    sys.exit(f'gpu-check: no CUDA device here (torch {torch.__version__})')
print('gpu-check:', torch.__version__, torch.cuda.get_device_name())" || exit 2
mkdir -p "$out"
rc=0
"$py" -m pytest -q -p no:cacheprovider -m "slow or not slow" -k cuda tests/test_agent.py tests/test_mlp_kernel.py \
    2>&1 | tee "$out/tests.txt" || rc=1
"$py" -m avtd_dist.bench.gpu --compile 2>&1 | tee "$out/bench.txt" || rc=1
"$py" -m avtd_dist.bench.gpu --matmul-precision high 2>&1 | tee "$out/bench-tf32.txt" || rc=1
exit $rc
