#!/usr/bin/env bash
# Lint and format check (ruff, pyproject.toml), then the whole test suite against Blender 5.0
# (.venv, bpy 5.0.1) and the Blender side of it against Blender 4.5 LTS (.venv45, bpy 4.5.15), the
# two side by side, creating the venvs first if needed (scripts/setup_venv.sh, both at once).
# Extra arguments go to pytest:  bash scripts/test.sh -k install -x
# Exits non-zero unless both runs pass; "no tests collected" (pytest exit 5) fails too.
set -uo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"

TARGETS=(".venv 5.0.1" ".venv45 4.5.15")
# What each runs: everything on 5.0; on 4.5 what touches Blender (the pure core is the same code on the
# same pinned numpy and scipy in both venvs: once is enough).
declare -A SUITES=([.venv]="tests" [.venv45]="tests/blender tests/farm tests/test_architecture.py")
failures=()
start=$SECONDS
LOGS=$(mktemp -d)
trap 'rm -rf "$LOGS"' EXIT

# The venvs side by side (pip downloads and installs, each into its own venv).
for target in "${TARGETS[@]}"; do
    read -r venv bpy_version <<< "$target"
    { bash scripts/setup_venv.sh "$venv" "$bpy_version"; echo $? > "$LOGS/setup_rc$venv"; } > "$LOGS/setup$venv.log" 2>&1 &
done
wait
ready=()
for target in "${TARGETS[@]}"; do
    read -r venv bpy_version <<< "$target"
    if [ "$(cat "$LOGS/setup_rc$venv" 2>/dev/null)" = 0 ]; then
        ready+=("$target")
    else
        cat "$LOGS/setup$venv.log"
        failures+=("Blender $bpy_version: venv setup failed")
    fi
done

# ruff comes with the first venv; seconds, and a style slip fails the run like a test.
if [ -x .venv/bin/ruff ]; then
    echo "ruff: lint and format check"
    if ! { .venv/bin/ruff check addon scripts tests && .venv/bin/ruff format --check addon scripts tests; }; then
        failures+=("ruff: lint or format (fix with: .venv/bin/ruff check --fix . && .venv/bin/ruff format .)")
    fi
fi

# Both Blender versions at once, one pytest each (the machine's two cores); each log is shown when both
# are done. FACELBS_SERIAL=1 runs them one after the other, output as it comes.
run_suite() {
    local venv=$1 bpy_version=$2
    echo
    echo "=================================================================="
    echo "  FaceLBS tests: Blender $bpy_version (bpy in $venv): ${SUITES[$venv]}"
    echo "=================================================================="
    local t0=$SECONDS
    # shellcheck disable=SC2086  # the suite is a list of paths
    "$venv/bin/python" -m pytest ${SUITES[$venv]} -q "${@:3}"
    local rc=$?
    [ $rc -eq 0 ] && echo "--> Blender $bpy_version: passed ($((SECONDS - t0)) s)"
    return $rc
}
declare -A pids
for target in "${ready[@]}"; do
    read -r venv bpy_version <<< "$target"
    if [ "${FACELBS_SERIAL:-0}" = 1 ]; then
        run_suite "$venv" "$bpy_version" "$@"
        echo $? > "$LOGS/rc$venv"
    else
        echo "running the tests on Blender $bpy_version ($venv) ..."
        { run_suite "$venv" "$bpy_version" "$@"; echo $? > "$LOGS/rc$venv"; } > "$LOGS/test$venv.log" 2>&1 &
        pids[$venv]=$!
    fi
done
for target in "${ready[@]}"; do
    read -r venv bpy_version <<< "$target"
    if [ -n "${pids[$venv]:-}" ]; then
        wait "${pids[$venv]}"
        cat "$LOGS/test$venv.log"
    fi
    rc=$(cat "$LOGS/rc$venv" 2>/dev/null || echo 1)
    # A selection (-k ...) may hold nothing that touches Blender: then 4.5 has nothing to run.
    if [ "$rc" = 5 ] && [ $# -gt 0 ] && [ "$venv" != .venv ]; then
        echo "(Blender $bpy_version: the selection holds no Blender test)"
        rc=0
    fi
    case $rc in
        0) ;;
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
