#!/usr/bin/env bash
# The test command: sets everything up on a fresh Debian/Ubuntu machine, then runs ruff, mypy
# and pytest. Extra arguments go to pytest.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
COMPANION_EXTRAS="${COMPANION_EXTRAS:-dev,train}" bash scripts/bootstrap.sh
.venv/bin/ruff check companion tests benchmarks
.venv/bin/ruff format --check companion tests benchmarks
.venv/bin/mypy
.venv/bin/python -m pytest "$@"
