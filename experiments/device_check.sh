#!/usr/bin/env bash
# The GPU checks in one go, for a machine with CUDA: the device tests (GPU results against the
# CPU's) and the GPU timings of the correspondence benchmark (one ~600k-vertex scan per method,
# and 40 such scans through correspond_batch). Run from the repository root:
#
#     bash experiments/device_check.sh [LOG_DIR]
#
# Works without installing the project (it puts the checkout on PYTHONPATH), so that a bare
# machine with PyTorch will do. Environment:
#   TORCHMORPH_WHEELS  a folder of wheels to install offline first (e.g. trimesh, libigl, where
#                      the machine lacks them; without pymeshlab the tests that clean scans skip,
#                      saying so, and the benchmark's reference scan stays uncleaned)
#   TORCHMORPH_DATA    the shared face data (the benchmark needs sfm/sfm_shape_3448.npz)
#   DEVICE             the device to check (default cuda)
# Each step's output goes to LOG_DIR (default ./device_logs) as well as the terminal; the exit
# status is non-zero when a step failed. The steps are capped at 200 + 330 s (a lent machine runs
# one command for at most 10 minutes); here, on 2 CPU cores with DEVICE=cpu, they take 30 + 70 s.
set -uo pipefail
cd "$(dirname "$0")/.."
LOG="${1:-device_logs}"
DEVICE="${DEVICE:-cuda}"
mkdir -p "$LOG"
export PYTHONUNBUFFERED=1 MPLBACKEND=Agg
if [ -n "${TORCHMORPH_WHEELS:-}" ]; then
    SITE="$(mktemp -d)"
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$SITE" \
        "$TORCHMORPH_WHEELS"/*.whl || exit 1
    export PYTHONPATH="$SITE:${PYTHONPATH:-}"
fi
export PYTHONPATH="$PWD:${PYTHONPATH:-}"
status=0
python3 - <<'EOF' 2>&1 | tee "$LOG/machine.txt" || status=1
import os, torch
print("torch", torch.__version__, "CUDA", torch.version.cuda, "available", torch.cuda.is_available())
if torch.cuda.is_available():
    print(torch.cuda.get_device_name(0), f"{torch.cuda.get_device_properties(0).total_memory / 2**30:.0f} GiB")
print("CPU threads", torch.get_num_threads(), "| data", os.environ.get("TORCHMORPH_DATA", "(default)"))
EOF
TORCHMORPH_TEST_DEVICE="$DEVICE" timeout 200 python3 -m pytest -q -rs -p no:cacheprovider tests/test_device.py \
    2>&1 | tee "$LOG/test_device.log" || status=1
timeout 330 python3 experiments/benchmark_correspondence.py --skip-sfm --skip-real --device "$DEVICE" \
    2>&1 | tee "$LOG/benchmark_device.log" || status=1
exit $status
