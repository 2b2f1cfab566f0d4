#!/usr/bin/env bash
# One-shot GPU benchmark of a full bonn81 x bonn81 BTF at 512² (btfcap reconstruct --device cuda).
# Run from the repository root on a machine with an NVIDIA GPU:   bash benchmarks/gpu_bench.sh
# It installs nothing from the network: it uses whichever Python already has numpy, scipy,
# opencv, OpenEXR and a CUDA build of torch ($PYTHON, then .venv/bin/python, then python3), and
# says clearly what is missing otherwise. Output: the benchmark report (JSON) on stdout and in
# $OUT/gpu_bench.json when $OUT is set.
set -u
cd "$(dirname "$0")/.."
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || echo "nvidia-smi: not available"
PY=""
for cand in "${PYTHON:-}" .venv/bin/python python3 python; do
  [ -n "$cand" ] && command -v "$cand" >/dev/null 2>&1 && { PY="$cand"; break; }
done
[ -z "$PY" ] && { echo "gpu_bench: no Python found (set PYTHON=...)"; exit 2; }
echo "python: $PY ($($PY --version 2>&1))"
$PY - <<'PYEOF'
import importlib, sys
missing = []
for mod in ("numpy", "scipy", "cv2", "OpenEXR", "torch"):
    try:
        importlib.import_module(mod)
    except Exception as exc:  # report every missing module at once
        missing.append(f"{mod} ({exc.__class__.__name__}: {exc})")
if missing:
    print("gpu_bench: this Python lacks: " + "; ".join(missing))
    print("gpu_bench: install them (pip install -e '.[gpu]' with a CUDA wheel of torch) and rerun")
    sys.exit(3)
import torch
print(f"torch {torch.__version__}, CUDA build {torch.version.cuda}, cuda available: {torch.cuda.is_available()}")
if not torch.cuda.is_available():
    print("gpu_bench: torch sees no CUDA device (a CPU-only build, or no driver); nothing to time")
    sys.exit(4)
print("device:", torch.cuda.get_device_name(0))
PYEOF
rc=$?
[ "$rc" != 0 ] && exit "$rc"
export OMP_NUM_THREADS=1
OUTFILE="${OUT:-/tmp}/gpu_bench.json"
# measured-set cache: a rerun skips the rendering (not part of the timed run anyway)
CACHE="${OUT:-/tmp}/gpu_bench_measured.npz"
timeout "${GPU_BENCH_TIMEOUT:-540}" $PY benchmarks/bench_full.py --device cuda --size 512 \
  --sampling bonn81 --reference-samples 2 --cache "$CACHE" --json | tee "$OUTFILE"
rc=${PIPESTATUS[0]}
[ "$rc" = 124 ] && echo "gpu_bench: stopped after ${GPU_BENCH_TIMEOUT:-540} s (timeout)"
exit "$rc"
