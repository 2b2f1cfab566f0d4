#!/usr/bin/env bash
# The package as a user gets it (make package-test; make test runs it):
#   1. build the sdist and the wheel (the wheel from the sdist), with no warning;
#   2. check their contents: the wheel ships every file of resources/ as processing/resources/
#      and nothing outside app/, rig/, processing/; the sdist holds the tests and their data,
#      and the calibration and packaging tests pass run from the unpacked sdist;
#   3. install the wheel into a fresh virtual environment with no extras and, from an empty
#      folder outside the checkout, run btfcap --version, btfcap demo (then open the exported
#      BTF with the OpenEXR library: 6561 slices), btfcap export ... --format bundle
#      (report.html), btfcap gui --help, btfcap firmware, and tools/check_install.py (resources,
#      every module imports, every import declared, each missing extra named);
#   4. each extra (gphoto2, raw, cluster, gpu, lens) in a venv of its own, its feature checked.
# An extra's venv is layered on the base one (a .pth file puts the base venv's site-packages on
# its path), so pip installs only what the extra adds, resolved against the very install that
# step 3 tested; torch is pinned to the CPU build in the project's venv (below). pip's cache
# serves repeated runs.
#
# Environment: PYTHON (the interpreter for the venvs, default python3), BUILD_PYTHON (one with
# the 'build' package, default .venv/bin/python), TEST_PYTHON (one with pytest, for the sdist's
# tests; default BUILD_PYTHON), PACKAGE_TEST_EXTRAS (default all four), TORCH_PIN (the torch
# version for the gpu extra; default the project venv's), KEEP=1 keeps the work folder.
set -euo pipefail

# The whole script is one function, read in full before it runs: editing or checking out the
# file during a run cannot change what runs.
main() {
REPO=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-python3}
BUILD_PYTHON=${BUILD_PYTHON:-$REPO/.venv/bin/python}
TEST_PYTHON=${TEST_PYTHON:-$BUILD_PYTHON}
# The interpreters are run from other folders below (the unpacked sdist, an empty run folder):
# a relative path is taken from where the script was started.
abs() { case "$1" in /*) echo "$1" ;; */*) echo "$PWD/$1" ;; *) command -v "$1" ;; esac; }
BUILD_PYTHON=$(abs "$BUILD_PYTHON")
TEST_PYTHON=$(abs "$TEST_PYTHON")
EXTRAS=${PACKAGE_TEST_EXTRAS-gphoto2 raw cluster gpu lens}
WORK=$(mktemp -d "${TMPDIR:-/tmp}/btfcap-package.XXXXXX")
case "$WORK/" in "$REPO"/*) echo "package test: the work folder must be outside the checkout" >&2; exit 1 ;; esac
trap '[ "${KEEP:-0}" = 1 ] && echo "kept $WORK" || rm -rf "$WORK"' EXIT
unset PYTHONPATH PYTHONHOME  # nothing of the checkout may reach the installed program
export PIP_DISABLE_PIP_VERSION_CHECK=1 QT_QPA_PLATFORM=offscreen

T0=$(date +%s.%N)
TIMES=()
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }
step() { echo "== $* ($(since "$T0") s)"; }
fail() { echo "package test: FAIL: $*" >&2; exit 1; }
# pip, its output kept in a log: shown when it fails, else only what is not pip's note about
# this machine's index configuration.
pip_quiet() {
  if "$@" >"$WORK/pip.log" 2>&1; then
    grep -v "Location '.*' is ignored" "$WORK/pip.log" || true
  else
    cat "$WORK/pip.log"
    return 1
  fi
}

step "build sdist and wheel"
t=$(now)
"$BUILD_PYTHON" -m build --outdir "$WORK/dist" "$REPO" >"$WORK/build.log" 2>&1 \
  || { cat "$WORK/build.log"; fail "the build failed"; }
# pip's own notes about this machine's index configuration are not the build's warnings.
if grep -i "warn" "$WORK/build.log" | grep -v "Location '.*' is ignored"; then
  fail "the build warns (above)"
fi
TIMES+=("build $(since "$t") s")
SDIST=$(ls "$WORK"/dist/btfcap-*.tar.gz)
WHEEL=$(ls "$WORK"/dist/btfcap-*.whl)
WHEEL_BYTES=$(stat -c %s "$WHEEL")
echo "sdist $(basename "$SDIST") $(stat -c %s "$SDIST") bytes; wheel $(basename "$WHEEL") $WHEEL_BYTES bytes"

step "contents of the wheel and the sdist"
"$PYTHON" - "$REPO" "$WHEEL" "$SDIST" <<'EOF'
import subprocess, sys, tarfile, zipfile
from pathlib import Path

repo, wheel, sdist = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
# The checkout's files as git sees them (tracked, plus new files that are not ignored).
listed = subprocess.run(
    ["git", "-C", str(repo), "ls-files", "--cached", "--others", "--exclude-standard"],
    capture_output=True, text=True, check=True,
).stdout.split()
tracked = {f for f in listed if (repo / f).is_file()}
problems = []
names = set(zipfile.ZipFile(wheel).namelist())
for f in sorted(t for t in tracked if t.startswith("resources/")):
    if f"processing/{f}" not in names:
        problems.append(f"wheel lacks processing/{f}")
tops = {n.split("/")[0] for n in names}
extra_tops = {t for t in tops if t not in ("app", "rig", "processing") and not t.endswith(".dist-info")}
if extra_tops:
    problems.append(f"wheel installs top-level {sorted(extra_tops)}")
if not any(n.endswith(".dist-info/licenses/LICENSE") for n in names):
    problems.append("wheel lacks its LICENSE")
root = Path(sdist).name[: -len(".tar.gz")]
members = {m.split("/", 1)[1] for m in tarfile.open(sdist).getnames() if "/" in m}
want = {t for t in tracked if t.split("/")[0] in ("app", "rig", "processing", "resources", "tests", "benchmarks")}
want |= {"LICENSE", "README.md", "pyproject.toml", "Makefile"}
for f in sorted(want - members):
    problems.append(f"sdist lacks {f}")
for p in problems:
    print("FAIL", p)
if problems:
    sys.exit(1)
data = sorted(m for m in members if m.startswith("tests/data/"))
print(f"ok   wheel: {len(names)} files, every resource; sdist: {len(members)} files, "
      f"tests and their {len(data)} data files")
EOF

step "the sdist's tests, run from the unpacked sdist with their data"
# What a packager does: the tests that read the real calibration photos and the packaging rules,
# from the sdist alone (the project's dev environment provides pytest).
tar -xzf "$SDIST" -C "$WORK"
(cd "$WORK/$(basename "$SDIST" .tar.gz)" \
  && PYTHONPATH=. "$TEST_PYTHON" -m pytest -p no:cacheprovider -q -n 0 \
     tests/test_calibration.py tests/test_packaging.py) || fail "the sdist's tests"

step "fresh venv, the wheel with no extras"
"$PYTHON" -m venv "$WORK/venv"
BIN="$WORK/venv/bin"
t=$(now)
pip_quiet "$BIN/python" -m pip install -q "$WHEEL" || fail "pip install of the wheel failed"
INSTALL_S=$(since "$t")
TIMES+=("install (no extras) $INSTALL_S s")

RUN="$WORK/run"  # an empty folder outside the checkout
mkdir "$RUN"
cd "$RUN"

step "btfcap --version"
want="btfcap $("$PYTHON" -c 'import sys, tomllib; print(tomllib.load(open(sys.argv[1], "rb"))["project"]["version"])' "$REPO/pyproject.toml")"
got=$("$BIN/btfcap" --version)
[ "$got" = "$want" ] || fail "btfcap --version printed '$got', pyproject.toml says '$want'"
echo "ok   $got"

step "resources and imports of the installed program"
"$BIN/python" "$REPO/tools/check_install.py" || fail "install check (above)"

step "btfcap demo --out DIR"
t=$(now)
"$BIN/btfcap" demo --out "$RUN/demo" >"$WORK/demo.log" 2>&1 || { tail -20 "$WORK/demo.log"; fail "btfcap demo"; }
TIMES+=("demo $(since "$t") s")
tail -6 "$WORK/demo.log"
"$BIN/python" - "$RUN/demo/btf" <<'EOF' || fail "the demo's BTF"
import json, sys
from pathlib import Path
import numpy as np
import OpenEXR

folder = Path(sys.argv[1])
meta = json.loads((folder / "btf.json").read_text())
files = sorted(folder.glob("*.exr"))
size = None
for path in files:
    with OpenEXR.File(str(path)) as f:  # the OpenEXR library's own reader
        header = f.header()
        rgb = f.channels()["RGB"].pixels
        if size is None:
            size = rgb.shape
        assert rgb.shape == size and rgb.dtype.name == "float16", (path, rgb.shape, rgb.dtype)
        assert header["compression"] is not None and np.isfinite(rgb).all(), path
print(f"ok   {len(files)} EXR slices of {size} half floats opened with OpenEXR {OpenEXR.__version__}")
if len(files) != 6561:
    sys.exit(f"FAIL expected 6561 slices (bonn81 x bonn81), found {len(files)} in {folder}")
EOF

step "btfcap export SESSION --format bundle"
# paper13 x paper13 (169 slices) keeps this step short; the demo above wrote the full 6561.
"$BIN/btfcap" export "$RUN/demo/session" --format bundle --sampling paper13 --out "$RUN/bundle" \
  >"$WORK/export.log" 2>&1 || { tail -20 "$WORK/export.log"; fail "btfcap export --format bundle"; }
tail -1 "$WORK/export.log"
[ -s "$RUN/bundle/report.html" ] || fail "the bundle has no report.html"
grep -q "<html" "$RUN/bundle/report.html" || fail "report.html is not an HTML page"
echo "ok   report.html $(stat -c %s "$RUN/bundle/report.html") bytes"

step "btfcap gui --help, firmware, bench, --device cuda"
"$BIN/btfcap" gui --help >/dev/null || fail "btfcap gui --help"
"$BIN/btfcap" firmware --out "$RUN/firmware" >/dev/null || fail "btfcap firmware"
[ -s "$RUN/firmware/btfcap_shutter/btfcap_shutter.ino" ] || fail "btfcap firmware wrote no sketch"
if out=$("$BIN/btfcap" bench --no-reference 2>&1); then fail "btfcap bench ran outside a checkout"; fi
echo "$out" | grep -q "source checkout" || fail "btfcap bench: $out"
echo "ok   outside a checkout: $out"
if out=$("$BIN/btfcap" reconstruct "$RUN/demo/session" --device cuda 2>&1); then
  fail "--device cuda ran without torch"
fi
echo "$out" | grep -q "btfcap\[gpu\]" || fail "--device cuda without torch: $out"
echo "ok   $out"
echo "ok   gui --help; firmware"

# The gpu extra gets the CPU build of PyTorch that make test installed into the project's venv
# (the same version, from pip's cache or the machine's wheels): torch from PyPI is the CUDA build,
# ~3 GB with its NVIDIA libraries, where the CPU build runs the same code path.
TORCH_CPU_INDEX=https://download.pytorch.org/whl/cpu
TORCH_PIN=${TORCH_PIN-$("$BUILD_PYTHON" -c 'import importlib.metadata as m; print(m.version("torch"))' 2>/dev/null || true)}
BASE_SITE=$("$BIN/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
for extra in $EXTRAS; do
  step "extra $extra in a venv of its own"
  venv="$WORK/venv-$extra"
  "$PYTHON" -m venv "$venv"
  site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
  echo "$BASE_SITE" >"$site/btfcap-base.pth"
  pins=()
  if [ "$extra" = gpu ] && [ -n "$TORCH_PIN" ]; then pins=("torch==$TORCH_PIN"); fi
  t=$(now)
  if ! pip_quiet "$venv/bin/python" -m pip install -q "$WHEEL[$extra]" "${pins[@]}"; then
    [ ${#pins[@]} -gt 0 ] || fail "pip install btfcap[$extra]"
    # The pinned CPU build where make test found it: PyTorch's own index.
    pip_quiet "$venv/bin/python" -m pip install -q --extra-index-url "$TORCH_CPU_INDEX" \
      "$WHEEL[$extra]" "${pins[@]}" || fail "pip install btfcap[$extra] ${pins[*]}"
  fi
  TIMES+=("install extra $extra $(since "$t") s")
  "$venv/bin/python" "$REPO/tools/check_install.py" --extra "$extra" || fail "extra $extra (above)"
done

step "done"
echo "wheel $(basename "$WHEEL"): $WHEEL_BYTES bytes; clean-venv install (no extras): $INSTALL_S s"
printf '  %s\n' "${TIMES[@]}"
echo "package test passed in $(since "$T0") s"
}

main "$@"
