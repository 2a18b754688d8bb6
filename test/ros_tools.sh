#!/usr/bin/env bash
# `make ros-tools`: the real ROS 2 tools on the pip-only machines, from ../shared/ros (see its README and
# ../shared/ROS-ON-PIP.md). Into .venv: the index dependencies pinned in requirements-ros-tools.txt, then the
# ros2cli / launch / launch_ros wheels of ../shared/ros/wheels, pinned and offline. Into the workspace
# .ros-ws/: the message packages of ../shared/ros/src (vision_msgs, composition_interfaces) and this
# checkout's hapfi_ros, built with colcon, and .ros-ws/setup.bash. Each of the three build stages is redone
# only when what it is made from changed (a content fingerprint in a stamp file): with nothing to do it takes a fraction of a second.
# HAPFI_ROS_TOOLS names another folder than ../shared/ros.
set -euo pipefail
trap 'echo "ros-tools: failed at line $LINENO: $BASH_COMMAND" >&2' ERR
# shellcheck source=test/ros_lib.sh
source "$(dirname "$0")/ros_lib.sh"
tools="${HAPFI_ROS_TOOLS:-$repo/../shared/ros}"
ws="$repo/.ros-ws"

# The wheels of ../shared/ros/wheels (see its README), pinned: a folder with other versions fails here.
TOOL_WHEELS=(rosidl_runtime_py==0.13.1
             ros2cli==0.32.2 ros2pkg==0.32.2 ros2run==0.32.2 ros2topic==0.32.2 ros2node==0.32.2 ros2param==0.32.2
             ros2service==0.32.2 ros2lifecycle==0.32.2 ros2interface==0.32.2
             launch==3.4.3 launch_xml==3.4.3 launch_yaml==3.4.3 launch_ros==0.26.6 ros2launch==0.26.6)
MESSAGE_PACKAGES=(vision_msgs composition_interfaces)

if [ ! -d "$tools/wheels" ] || [ ! -d "$tools/src" ]; then
    echo "ros-tools: $tools not found (or without wheels/ and src/). It holds the ros2 command line, launch" \
         "and the vision_msgs / composition_interfaces sources that PyPI lacks; without it the ros2 CLI and" \
         "launch tests skip. On a machine with ROS 2 Jazzy installed, use its own tools instead" \
         "(source /opt/ros/jazzy/setup.bash; apt install ros-jazzy-vision-msgs; colcon build)." >&2
    exit 2
fi
tools="$(cd "$tools" && pwd)"
for package in "${MESSAGE_PACKAGES[@]}"; do
    [ -f "$tools/src/$package/package.xml" ] || { echo "ros-tools: $tools/src/$package/package.xml missing" >&2; exit 2; }
done
[ -x "$venv/bin/python" ] || { echo "ros-tools: $venv missing: run make setup first" >&2; exit 2; }

# fingerprint PATH...: a hash of the names and contents of every file under the PATHs, this script and its
# library (a changed recipe rebuilds too).
fingerprint() {
    find "$@" "$repo/test/ros_tools.sh" "$repo/test/ros_lib.sh" -type f -not -path '*/__pycache__/*' \
            -not -name '*.pyc' -print0 | LC_ALL=C sort -z | xargs -0 sha256sum | sha256sum | cut -d' ' -f1
}
# fresh STAMP FINGERPRINT OUTPUT...: whether STAMP holds FINGERPRINT and every OUTPUT exists.
fresh() {
    local stamp="$1" print="$2" output
    shift 2
    [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$print" ] || return 1
    for output in "$@"; do [ -e "$output" ] || return 1; done
}

start_ms=$(($(date +%s%N) / 1000000))
did=()
mkdir -p "$ws"
touch "$ws/COLCON_IGNORE"  # a colcon build crawling the checkout must not find the copies in here
exec 9> "$ws/.lock"
flock 9  # one run at a time (make test, and pytest's ros_tools fixture, may start it at once)

# 1. The wheels, into .venv.
stamp="$venv/.ros-tools"
print="$(fingerprint "$repo/requirements-ros-tools.txt" "$tools/wheels")"
if ! fresh "$stamp" "$print" "$venv/bin/ros2"; then
    echo "ros-tools: installing the ROS 2 tools into $venv"
    "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$repo/requirements-ros-tools.txt"
    # --no-deps: their Python dependencies came with requirements-ros-tools.txt, and ament_index_python
    # is installed under the name ros-ament-index-python, which pip would not count.
    "$venv/bin/python" -m pip install -q --disable-pip-version-check --no-index --no-deps \
        --find-links "$tools/wheels" "${TOOL_WHEELS[@]}"
    echo "$print" > "$stamp"
    did+=(wheels)
fi

# 2. The message packages, built from source on the venv's wheels (the versions of the ROS wheels, numpy and
#    empy installed there are part of the fingerprint). ament_lint_auto is not installed: no BUILD_TESTING.
stamp="$ws/.stamp-messages"
installed="$(find "$venv/lib/python3.11/site-packages" -maxdepth 1 -name '*.dist-info' \
            \( -name 'ros*' -o -name 'numpy*' -o -name 'empy*' -o -name 'colcon*' \) -printf '%f\n' \
            | LC_ALL=C sort | sha256sum | cut -d' ' -f1)"
print="$(fingerprint "${MESSAGE_PACKAGES[@]/#/$tools/src/}") $installed"
if ! fresh "$stamp" "$print" "${MESSAGE_PACKAGES[@]/#/$ws/install/}"; then
    echo "ros-tools: building ${MESSAGE_PACKAGES[*]} into $ws (1 to 2 minutes on 2 cores)"
    # The message wheels' exported CMake files hard-code their build machine's Python and numpy include
    # folders: rewritten to this venv's, else every package that depends on std_msgs fails at CMake
    # generate. Here, not when installing: `make setup` reinstalls some of those wheels when it updates.
    read -r python_include numpy_include < <("$venv/bin/python" -c \
        "import sysconfig, numpy; print(sysconfig.get_paths()['include'], numpy.get_include())")
    mapfile -d '' baked < <(grep -rlZ --include='*.cmake' /opt/python/cp311-cp311/ "$venv/share" || true)
    if [ ${#baked[@]} -gt 0 ]; then
        sed -i -e "s|/opt/python/cp311-cp311/include/python3.11|$python_include|g" \
               -e "s|/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include|$numpy_include|g" \
               "${baked[@]}"
    fi
    if grep -rl --include='*.cmake' /opt/python/cp311-cp311/ "$venv/share"; then
        echo "ros-tools: the CMake files above still name /opt/python/cp311-cp311/ (a path to add here)" >&2
        exit 1
    fi
    for package in "${MESSAGE_PACKAGES[@]}"; do rm -rf "$ws/build/$package" "$ws/install/$package"; done
    colcon_build "$ws" "$ws/colcon-messages.log" --paths "${MESSAGE_PACKAGES[@]/#/$tools/src/}" \
        --cmake-args -DBUILD_TESTING=OFF "-DPython3_EXECUTABLE=$venv/bin/python"
    echo "$print" > "$stamp"
    did+=("${MESSAGE_PACKAGES[@]}")
fi

# 3. This checkout's package, staged (the package inputs only) and built afresh.
stamp="$ws/.stamp-hapfi_ros"
print="$(cd "$repo" && fingerprint "${PACKAGE_INPUTS[@]}")"
if ! fresh "$stamp" "$print" "$ws/install/hapfi_ros/lib/hapfi_ros/planner"; then
    echo "ros-tools: building hapfi_ros into $ws"
    rm -rf "$ws/build/hapfi_ros" "$ws/install/hapfi_ros"
    stage_package "$ws/src/hapfi_ros"
    colcon_build "$ws" "$ws/colcon-hapfi_ros.log" --paths "$ws/src/hapfi_ros"
    echo "$print" > "$stamp"
    did+=(hapfi_ros)
fi

# 4. The one file to source (test/ros_ws_setup.bash; it finds the workspace and the venv from where it lies).
cp "$repo/test/ros_ws_setup.bash" "$ws/setup.bash"

took_ms=$(($(date +%s%N) / 1000000 - start_ms))
took="$((took_ms / 1000)).$((took_ms % 1000 / 100))"
if [ ${#did[@]} -eq 0 ]; then
    echo "ros-tools: up to date ($ws, checked in $took s): source .ros-ws/setup.bash"
else
    echo "ros-tools: built ${did[*]} in $took s: source .ros-ws/setup.bash"
fi
