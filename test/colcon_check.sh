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
            share/hapfi_ros/config/planner.yaml share/hapfi_ros/launch/planner.launch.py \
            share/hapfi_ros/launch/closed_loop.launch.py share/hapfi_ros/launch/replay.launch.py; do
    if [ -e "install/hapfi_ros/$path" ]; then echo "ok      install/hapfi_ros/$path"; else echo "MISSING install/hapfi_ros/$path"; status=1; fi
done
[ "$status" = 0 ] || exit 1
# shellcheck disable=SC1091
PATH="$venv/bin:$PATH" bash -c "source install/setup.bash && install/hapfi_ros/lib/hapfi_ros/hapfi --help > /dev/null && install/hapfi_ros/lib/hapfi_ros/alfred_player --help > /dev/null && install/hapfi_ros/lib/hapfi_ros/alfred_sim --help > /dev/null"
# Shipped names resolve to the install's share folder, from a folder outside the checkout.
# shellcheck disable=SC1091
found="$(PATH="$venv/bin:$PATH" bash -c "source install/setup.bash && python -c 'from hapfi_ros.paths import \
find_shipped_model, find_shipped_path; print(find_shipped_model(\"hapfi-full\"), find_shipped_path(\"bags\", \"bags/\"))'")"
if [ "$found" != "$ws/install/hapfi_ros/share/hapfi_ros/models/hapfi-full $ws/install/hapfi_ros/share/hapfi_ros/bags" ]; then
    echo "shipped names resolved to '$found', not to the install's share folder"; exit 1
fi
echo "ok      hapfi-full and bags/ resolve to install/hapfi_ros/share/hapfi_ros"
echo "colcon check passed"
