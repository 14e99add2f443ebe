# Sourced by scripts/test and scripts/run: create .venv if missing, install the project and its
# dependencies into it, and set the ROS environment (localhost-only discovery, ament index).
#
# The install is a regular (non-editable) pip install, because only that puts the data files
# where ROS looks for them: <prefix>/share/ament_index/..., <prefix>/share/insar_metrology/ and
# the `ros2 run` launchers in <prefix>/lib/insar_metrology/.  It is redone whenever a source file
# changed (a hash of the tree is kept in .venv).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating $VENV" >&2
    "$PY" -m venv "$VENV"
fi
STAMP="$VENV/.insar_metrology_installed"
HASH="$(cd "$ROOT" && for p in setup.py package.xml resource src config msgs_spec scripts/ros2_entry; do
            if [ -e "$p" ]; then find "$p" -type f ! -name '*.pyc' ! -path '*/__pycache__/*'; fi; done \
        | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -c1-16)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$HASH" ]; then
    echo "[setup] installing insar_metrology and its dependencies into $VENV" >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "$ROOT[ros,test,colcon,bench,campaign,view]" 2>&1 \
        | { grep -v "^WARNING: Location" || true; } >&2
    # Reinstall the project itself even when its version did not change.
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps \
        --force-reinstall "$ROOT" 2>&1 | { grep -v "^WARNING: Location" || true; } >&2
    rm -rf "$ROOT/build" "$ROOT"/src/*.egg-info
    "$VENV/bin/python" -c "import insar_metrology, rclpy" \
        || { echo "[setup] install failed" >&2; exit 1; }
    echo "$HASH" > "$STAMP"
fi
export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export PATH="$VENV/bin:$PATH"
