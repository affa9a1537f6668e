#!/usr/bin/env bash
# The README's test command: a fresh venv with the test extras, the oracle venvs, then pytest.
#   FPEVAL_VENV          where the project venv goes (default: .venv in the clone)
#   FPEVAL_ORACLE_HOME   where the oracle venvs go (default: ~/.cache/fpeval-oracles)
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${FPEVAL_VENV:-.venv}"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/python" -m pip install -q -e ".[test]"
bash scripts/setup_oracles.sh
"$venv/bin/ruff" check .
set +e
"$venv/bin/python" -m pytest "$@"
rc=$?
set -e
if [ $rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi
exit $rc
