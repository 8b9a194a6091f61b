#!/usr/bin/env bash
# Create the project venv (EXO_VENV, default .venv) if missing and install the project with its dev extra,
# at the versions of deploy/requirements.lock (run time, what the image installs) and
# deploy/dev-constraints.txt (test tools): a release on the index changes nothing until someone
# upgrades on purpose (deploy/make_lock.py says how).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${EXO_VENV:-.venv}"
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  for c in python3.11 python3.12 python3.13 python3; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then PY="$c"; break; fi
  done
fi
[ -n "$PY" ] || { echo "need Python >= 3.11" >&2; exit 1; }
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
fi
if ! "$VENV/bin/python" -c 'import exo_ul8, zenoh, pinocchio, filterpy, can, mcap, pytest, hypothesis' 2>/dev/null \
   || [ pyproject.toml -nt "$VENV/.installed" ] || [ deploy/requirements.lock -nt "$VENV/.installed" ] \
   || [ deploy/dev-constraints.txt -nt "$VENV/.installed" ]; then
  # pip takes no hashes in a constraints file (they would switch on --require-hashes): pins only
  grep -hE '^[A-Za-z0-9._-]+==' deploy/requirements.lock deploy/dev-constraints.txt \
    | sed 's/[[:space:]]*\\$//' > "$VENV/constraints.txt"
  "$VENV/bin/pip" install -q -c "$VENV/constraints.txt" -e '.[dev]'
  touch "$VENV/.installed"
fi
