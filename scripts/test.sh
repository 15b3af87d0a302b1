#!/usr/bin/env bash
# The default test suite (slow training runs are excluded by the 'slow' marker).
set -uo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
# Three workers (pytest-xdist): most tests wait on subprocesses, sessions and sockets, so three
# workers keep 2 cores busy. PYTEST_WORKERS=N sets the number; 0 runs in this process alone.
# PYTEST_REVERSE=1 runs the tests in reverse order (tests/reverse_order.py): a test that passes
# only after another one ran fails in one of the two orders. .ci/run sets it.
order=()
if [ "${PYTEST_REVERSE:-0}" = "1" ]; then
  order=(-p tests.reverse_order)
fi
python -m pytest -q -n "${PYTEST_WORKERS:-3}" --durations=15 "${order[@]}" "$@"
rc=$?
if [ "$rc" -eq 5 ]; then
  echo "no tests were collected" >&2
fi
exit "$rc"
