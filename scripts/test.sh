#!/usr/bin/env bash
# The README's test command: the venv with the test extras, the oracle venvs, ruff, then pytest.
#
#   bash scripts/test.sh            the default tier: every test not marked `slow` (unit, property,
#                                   CLI contracts, at least one oracle parity case per protocol and
#                                   model path); minutes on 2 cores (docs/testing.md)
#   bash scripts/test.sh --full     everything, the `slow` sweeps and full-size runs too (CI: .ci/run)
#   bash scripts/test.sh [--full] ARGS   ARGS go to pytest; a `-m EXPR` of yours is combined
#                                   with the tier ("(EXPR) and not slow" in the default tier)
#
#   FPEVAL_VENV          where the project venv goes (default: .venv in the clone)
#   FPEVAL_ORACLE_HOME   where the oracle venvs go (default: ~/.cache/fpeval-oracles)
#   FPEVAL_TEST_JOBS     pytest-xdist workers (-n), when pytest-xdist is installed (default: none)
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${FPEVAL_VENV:-.venv}"

full=0
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --full) full=1 ;;
    -m) shift; args+=(-m "$1"); marker_given=1 ;;
    *) args+=("$1") ;;
  esac
  shift
done
if [ $full -eq 0 ]; then
  if [ "${marker_given:-0}" = 1 ]; then  # the user's -m, within the default tier
    for i in "${!args[@]}"; do
      if [ "${args[$i]}" = "-m" ]; then args[$((i + 1))]="(${args[$((i + 1))]}) and not slow"; fi
    done
  else
    args=(-m "not slow" "${args[@]}")
  fi
fi

[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
# Reinstall only when pyproject.toml changed since the last install (a warm run skips pip).
stamp="$venv/.fpeval-test-install"
want="$(sha1sum pyproject.toml | cut -d' ' -f1) $(pwd)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  "$venv/bin/python" -m pip install -q --upgrade pip
  "$venv/bin/python" -m pip install -q -e ".[test]"
  echo "$want" > "$stamp"
fi
# Byte-compile the checkout as pip compiles a regular install: with PYTHONDONTWRITEBYTECODE set
# (usual in containers) the editable install would compile every module it imports at every
# start, 0.1-0.15 s of each command. Only stale files are rewritten.
"$venv/bin/python" -m compileall -q -j 0 fpeval metrics converters > /dev/null
bash scripts/setup_oracles.sh
"$venv/bin/ruff" check .
if [ -n "${FPEVAL_TEST_JOBS:-}" ] && "$venv/bin/python" -c "import xdist" 2>/dev/null; then
  args=(-n "$FPEVAL_TEST_JOBS" --dist loadfile "${args[@]}")  # a module stays on one worker: its oracle run is made once
fi
set +e
"$venv/bin/python" -m pytest "${args[@]}"
rc=$?
set -e
if [ $rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi
exit $rc
