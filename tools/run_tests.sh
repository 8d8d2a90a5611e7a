#!/usr/bin/env bash
# Hermetic test run: ROS logs in a temp dir, field type checks on, localhost-only discovery
# (each test picks its own domain id in test/conftest.py), Fast DDS shared-memory leftovers cleaned.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
export PATH="$PWD/$VENV/bin:$PATH"
export AMENT_PREFIX_PATH="$PWD/$VENV"
export ROS_PYTHON_CHECK_FIELDS=1          # read when message modules import: export before pytest starts
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
unset ROS_LOCALHOST_ONLY                  # it would override the range above
export ROS_LOG_DIR
ROS_LOG_DIR=$(mktemp -d -t doe_ros_roslog.XXXXXX)
export MPLBACKEND=Agg
# Small test models run ~10x slower with 2 OpenMP threads on a shared 2-core box (thread hand-off).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

shm_clean() { command -v fastdds >/dev/null 2>&1 && fastdds shm clean >/dev/null 2>&1 || true; }
shm_clean
trap 'shm_clean; rm -rf "$ROS_LOG_DIR"' EXIT

set +e
python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "run_tests: pytest collected no tests; that is a failure, not a pass" >&2
  exit 1
fi
exit "$rc"
