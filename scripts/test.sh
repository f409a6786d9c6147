#!/usr/bin/env bash
# Install, then run the test suite (the runs marked "long" or "slow" are left out by default;
# -m "not slow" adds the long ones).
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh || exit 1
. .venv/bin/activate
python -m pytest -q "$@"
rc=$?
if [ $rc -eq 5 ]; then
  echo "pytest collected no tests: the suite is missing" >&2
fi
exit $rc
