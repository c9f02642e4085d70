#!/usr/bin/env bash
# Installs the Python client with its test extras in a fresh virtual environment and runs its
# tests against real daemons (the tests start `r3dcgi serve --backend sim` themselves), after
# ruff's lint and format checks of the package, its tests and examples/python.
#
#   bash clients/python/ci.sh                          # builds target/debug/r3dcgi if needed
#   R3DCGI_BIN=target/release/r3dcgi bash clients/python/ci.sh
#   bash clients/python/ci.sh -k events                # extra arguments go to pytest
#
# Environment (optional): R3DCGI_BIN (a built binary), PYTHON (default python3),
# PYCLIENT_VENV (where the venv goes; default a new one under ${TMPDIR:-/tmp}, removed after).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
python="${PYTHON:-python3}"

if [ -z "${R3DCGI_BIN:-}" ]; then
    (cd "$root" && cargo build --quiet --bin r3dcgi)
    R3DCGI_BIN="$root/target/debug/r3dcgi"
fi
export R3DCGI_BIN

if [ -n "${PYCLIENT_VENV:-}" ]; then
    venv="$PYCLIENT_VENV"
else
    venv="$(mktemp -d "${TMPDIR:-/tmp}/r3dcgi-pyclient.XXXXXX")"
    trap 'rm -rf "$venv"' EXIT
fi
"$python" -m venv "$venv"
# Not editable: the tests then see the package as a user's pip install gives it (py.typed included).
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$here[test]"
cd "$here"
# Lint and format first: a quick failure before the daemons start.
"$venv/bin/ruff" check --no-cache --config pyproject.toml src tests ../../examples/python
"$venv/bin/ruff" format --check --no-cache --config pyproject.toml src tests ../../examples/python
"$venv/bin/python" -m pytest -q -p no:cacheprovider "$@"
