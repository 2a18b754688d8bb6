# Sourced by test/colcon_check.sh and test/ros_tools.sh: where things are, what the package is made of,
# how it is staged for colcon and how colcon runs. One place for each, so the two builds cannot drift.
# shellcheck shell=bash

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo/.venv"

# What `setup.py` installs, and so everything a colcon build of hapfi_ros depends on: the package's code,
# its set-up files and the share/ trees (config, launch files, shipped models, bundled bags).
PACKAGE_INPUTS=(setup.py setup.cfg package.xml resource hapfi_ros config launch models bags)

# stage_package DEST: a clean copy of the package inputs in DEST (colcon builds it there, so nothing is
# written into the checkout and no package inside .venv/share or a workspace is found by mistake).
stage_package() {
    local dest="$1"
    rm -rf "$dest"
    mkdir -p "$dest"
    tar -C "$repo" --exclude=__pycache__ --exclude='*.egg-info' --exclude='*.pyc' -cf - "${PACKAGE_INPUTS[@]}" \
        | tar -C "$dest" -xf -
}

# colcon_build WS LOG ARGS...: `colcon build ARGS...` in workspace WS with the venv's colcon, output in LOG
# (printed when the build fails). Runs with the venv as the only underlay: a workspace sourced in the
# calling shell (PYTHONPATH, COLCON_PREFIX_PATH, AMENT_PREFIX_PATH) must not leak into the build.
colcon_build() {
    local ws="$1" log="$2"
    shift 2
    if ! (cd "$ws" && env -u PYTHONPATH -u COLCON_PREFIX_PATH PATH="$venv/bin:$PATH" \
            AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv" \
            colcon --log-base "$ws/log" build --event-handlers console_cohesion- "$@") > "$log" 2>&1; then
        cat "$log"
        echo "colcon build failed in $ws (log above, in $log)" >&2
        return 1
    fi
}
