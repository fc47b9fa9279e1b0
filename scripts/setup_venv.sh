#!/usr/bin/env bash
# Create (or bring up to date) a Python 3.11 venv with bpy==BPY_VERSION and
# requirements-dev.txt, every version pinned by requirements-lock.txt:
#   bash scripts/setup_venv.sh VENV BPY_VERSION
# e.g. `bash scripts/setup_venv.sh .venv 5.0.1` or `... .venv45 4.5.15`.
#
# Idempotent and quick: a stamp file in the venv holds a hash of the bpy version,
# requirements-dev.txt, requirements-lock.txt and this script; when it matches nothing is installed.
# The interpreter is $PYTHON, else python3.11, else python3 (must be 3.11: bpy
# wheels exist for Blender's Python only).
set -euo pipefail

if [ $# -ne 2 ]; then
    echo "usage: $0 VENV BPY_VERSION   (e.g. $0 .venv 5.0.1)" >&2
    exit 2
fi
VENV=$1
BPY_VERSION=$2
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
REQ="$ROOT/requirements-dev.txt"
LOCK="$ROOT/requirements-lock.txt"
STAMP="$VENV/.facelbs-venv-stamp"

say() { echo "setup_venv($VENV): $*" >&2; }
die() { say "error: $*"; exit 1; }

[ -f "$REQ" ] || die "$REQ not found"
[ -f "$LOCK" ] || die "$LOCK not found"
hash=$( { echo "bpy==$BPY_VERSION"; cat "$REQ" "$LOCK" "${BASH_SOURCE[0]}"; } | sha256sum | cut -d' ' -f1)

if [ -x "$VENV/bin/python" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$hash" ]; then
    exit 0  # up to date
fi

is_py311() { "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; }

if [ ! -x "$VENV/bin/python" ]; then
    py=""
    for cand in ${PYTHON:-} python3.11 python3; do
        if command -v "$cand" >/dev/null 2>&1 && is_py311 "$cand"; then py=$cand; break; fi
    done
    [ -n "$py" ] || die "no Python 3.11 found (tried ${PYTHON:+\$PYTHON=$PYTHON, }python3.11, python3); bpy needs 3.11"
    say "creating venv with $(command -v "$py") ($("$py" --version 2>&1))"
    "$py" -m venv "$VENV" || die "python -m venv failed (on Debian/Ubuntu: apt-get install python3.11-venv)"
fi
is_py311 "$VENV/bin/python" || die "$VENV exists but is not a Python 3.11 venv; remove it and rerun"

# Any stamp from now on would be stale if we fail half way.
rm -f "$STAMP"
pip=("$VENV/bin/python" -m pip --disable-pip-version-check -q)

say "installing bpy==$BPY_VERSION"
# The lock pins what bpy pulls in too (numpy, requests, ...), so every machine gets the same.
"${pip[@]}" install "bpy==$BPY_VERSION" -c "$LOCK" || die "pip install bpy==$BPY_VERSION failed"

# Hold numpy (and bpy) where bpy put them so nothing upgrades numpy past what Blender ships.
numpy_version=$("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("numpy"))') \
    || die "numpy did not come with bpy"
constraints=$(mktemp)
trap 'rm -f "$constraints"' EXIT
printf 'numpy==%s\nbpy==%s\n' "$numpy_version" "$BPY_VERSION" > "$constraints"

say "installing requirements-dev.txt (numpy held at $numpy_version, versions from requirements-lock.txt)"
"${pip[@]}" install -r "$REQ" -c "$constraints" -c "$LOCK" || die "pip install -r requirements-dev.txt failed"

"$VENV/bin/python" - "$BPY_VERSION" "$LOCK" <<'PY' || die "smoke check failed"
import importlib.metadata as m, sys
import numpy, scipy, cv2, pytest, c3d  # noqa: F401  (bpy is imported by the tests; it is slow to start)
assert m.version("bpy") == sys.argv[1], (m.version("bpy"), sys.argv[1])
assert int(numpy.__version__.split(".")[0]) < 2, numpy.__version__
# What is installed is what the lock says: a drifted venv fails here, not in a test.
pins = dict(l.split("==") for l in open(sys.argv[2]).read().split() if "==" in l and not l.startswith("#"))
wrong = {k: (m.version(k), v) for k, v in pins.items() if m.version(k) != v}
assert not wrong, f"installed != requirements-lock.txt: {wrong}"
PY

echo "$hash" > "$STAMP"
say "ready: bpy $BPY_VERSION, numpy $numpy_version"
