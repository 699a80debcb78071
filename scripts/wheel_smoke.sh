#!/usr/bin/env bash
# Smoke test of the release wheel: install dist/semloc-<version>-*.whl with its dependencies into a fresh
# virtualenv (nothing of this checkout on the path), then run `semloc --version` and a SIFT extraction
# of two Lund door photos (tests/data/lund_door), and check the features file it wrote.
# Usage: python -m build && bash scripts/wheel_smoke.sh   (PYTHON=... picks the interpreter)
# Dependencies resolve as pip is configured (index, find-links, its wheel cache); nothing is reused from
# the project's own .venv. Set SMOKE_KEEP=1 to keep the temporary folder.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
VERSION=$("$PY" -c "import tomllib; print(tomllib.load(open('pyproject.toml', 'rb'))['project']['version'])")
shopt -s nullglob
wheels=(dist/semloc-"$VERSION"-*.whl)
if [ "${#wheels[@]}" -ne 1 ]; then
  echo "wheel_smoke: expected one dist/semloc-$VERSION-*.whl, found ${#wheels[@]} (run python -m build)" >&2
  exit 1
fi
WHEEL="$ROOT/${wheels[0]}"
WORK=$(mktemp -d)
[ "${SMOKE_KEEP:-0}" = 1 ] || trap 'rm -rf "$WORK"' EXIT
t0=$(date +%s)
"$PY" -m venv "$WORK/venv"
"$WORK/venv/bin/python" -m pip install -q --upgrade pip
"$WORK/venv/bin/python" -m pip install -q "$WHEEL"
t1=$(date +%s)
cd "$WORK"  # run from outside the checkout: only the installed package can be imported
got=$("$WORK/venv/bin/semloc" --version)
[ "$got" = "semloc $VERSION" ] || { echo "wheel_smoke: semloc --version said '$got', expected 'semloc $VERSION'" >&2; exit 1; }
mkdir -p images
cp "$ROOT"/tests/data/lund_door/images/DSC_0001.JPG "$ROOT"/tests/data/lund_door/images/DSC_0002.JPG images/
"$WORK/venv/bin/semloc" extract --preset sift --images images --output features.h5 --set max_keypoints=1024
"$WORK/venv/bin/python" - <<'EOF'
import h5py
import semloc

assert "/venv/" in semloc.__file__, semloc.__file__
with h5py.File("features.h5", "r") as fh:
    for name in ("DSC_0001.JPG", "DSC_0002.JPG"):
        kp, desc = fh[name]["keypoints"], fh[name]["descriptors"]
        assert kp.shape[1] == 2 and 200 <= kp.shape[0] <= 1024, (name, kp.shape)
        assert desc.shape == (128, kp.shape[0]), (name, desc.shape)
        print(f"wheel_smoke: {name}: {kp.shape[0]} SIFT keypoints")
# the package data the wheel must carry
from importlib.resources import files

root = files("semloc")
for sub, pattern in (("presets", ".yaml"), ("weights", ".pth"), ("service/static", ".html")):
    assert any(p.name.endswith(pattern) for p in root.joinpath(sub).iterdir()), sub
EOF
t2=$(date +%s)
echo "wheel_smoke: semloc $VERSION from $(basename "$WHEEL"): install $((t1 - t0)) s, checks $((t2 - t1)) s"
