#!/usr/bin/env bash
# Run every property test randomised with a large example budget (CI runs them derandomised).
# Usage: bash scripts/stress.sh [EXAMPLES] [pytest args...]   (default 10000 examples per test)
set -euo pipefail
cd "$(dirname "$0")/.."
examples="${1:-10000}"
shift || true
unset CI
export FLATGP_STRESS_EXAMPLES="$examples"
files=$(grep -rl "@given" tests)
echo "stress: ${examples} randomised examples per property test in: ${files//$'\n'/ }"
exec .venv/bin/python -m pytest -v -p no:cacheprovider $files -k "not slow" "$@" \
  -o addopts="-m 'not slow'" --hypothesis-show-statistics
