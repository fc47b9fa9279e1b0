#!/usr/bin/env bash
# Lint and format check (ruff, pyproject.toml), then the whole test suite against Blender 5.0
# (.venv, bpy 5.0.1) and Blender 4.5 LTS (.venv45, bpy 4.5.15), creating the venvs first if
# needed (scripts/setup_venv.sh).
# Extra arguments go to pytest:  bash scripts/test.sh -k install -x
# Exits non-zero unless both runs pass; "no tests collected" (pytest exit 5) fails too.
set -uo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"

TARGETS=(".venv 5.0.1" ".venv45 4.5.15")
failures=()
start=$SECONDS

# ruff comes with the first venv; seconds, and a style slip fails the run like a test.
if bash scripts/setup_venv.sh .venv 5.0.1; then
    echo "ruff: lint and format check"
    if ! { .venv/bin/ruff check addon scripts tests && .venv/bin/ruff format --check addon scripts tests; }; then
        failures+=("ruff: lint or format (fix with: .venv/bin/ruff check --fix . && .venv/bin/ruff format .)")
    fi
fi

for target in "${TARGETS[@]}"; do
    read -r venv bpy_version <<< "$target"
    echo
    echo "=================================================================="
    echo "  FaceLBS tests: Blender $bpy_version (bpy in $venv)"
    echo "=================================================================="
    if ! bash scripts/setup_venv.sh "$venv" "$bpy_version"; then
        failures+=("Blender $bpy_version: venv setup failed")
        continue
    fi
    t0=$SECONDS
    "$venv/bin/python" -m pytest tests -q "$@"
    rc=$?
    case $rc in
        0) echo "--> Blender $bpy_version: passed ($((SECONDS - t0)) s)";;
        5) failures+=("Blender $bpy_version: no tests collected (pytest exit 5)");;
        *) failures+=("Blender $bpy_version: pytest exit $rc");;
    esac
done

echo
echo "=================================================================="
if [ ${#failures[@]} -eq 0 ]; then
    echo "  ALL PASSED on Blender 5.0.1 and 4.5.15 ($((SECONDS - start)) s)"
    echo "=================================================================="
    exit 0
fi
echo "  FAILED:"
for f in "${failures[@]}"; do echo "    $f"; done
echo "=================================================================="
exit 1
