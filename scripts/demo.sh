#!/usr/bin/env bash
# The main job on its embedded default: sets everything up, then runs `companion demo`.
# Extra arguments go to `companion demo`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
COMPANION_EXTRAS="${COMPANION_EXTRAS:-dev}" bash scripts/bootstrap.sh
exec .venv/bin/companion demo "$@"
