#!/usr/bin/env bash
# Builds this package alone with colcon in a temporary workspace and checks the ament layout
# that `ros2 run hapfi_ros <entry point>` relies on, then runs the installed `hapfi --help`.
set -euo pipefail
# shellcheck source=test/ros_lib.sh
source "$(dirname "$0")/ros_lib.sh"
ws="$(mktemp -d)"
trap 'rm -rf "$ws"' EXIT
stage_package "$ws/src/hapfi_ros"
colcon_build "$ws" "$ws/colcon.out" --base-paths src
cd "$ws"
status=0
for path in lib/hapfi_ros/hapfi lib/hapfi_ros/planner lib/hapfi_ros/alfred_player lib/hapfi_ros/alfred_sim \
            share/ament_index/resource_index/packages/hapfi_ros share/hapfi_ros/package.xml \
            share/hapfi_ros/config; do
    if [ -e "install/hapfi_ros/$path" ]; then echo "ok      install/hapfi_ros/$path"; else echo "MISSING install/hapfi_ros/$path"; status=1; fi
done
[ "$status" = 0 ] || exit 1
# shellcheck disable=SC1091
PATH="$venv/bin:$PATH" bash -c "source install/setup.bash && install/hapfi_ros/lib/hapfi_ros/hapfi --help > /dev/null && install/hapfi_ros/lib/hapfi_ros/alfred_player --help > /dev/null && install/hapfi_ros/lib/hapfi_ros/alfred_sim --help > /dev/null"
echo "colcon check passed"
