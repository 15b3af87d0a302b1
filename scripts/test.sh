#!/usr/bin/env bash
# The default test suite (slow training runs are excluded by the 'slow' marker).
set -uo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
# Two workers (pytest-xdist): most tests wait on subprocesses, sessions and sockets, so two
# workers share 2 cores well. PYTEST_WORKERS=0 runs in this process alone.
python -m pytest -q -n "${PYTEST_WORKERS:-2}" --durations=15 "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "no tests were collected" >&2
fi
exit "$rc"
