# shellcheck shell=bash
# Copied to .ros-ws/setup.bash by test/ros_tools.sh (`make ros-tools`). In bash, from any folder and
# without the venv activated:   source <checkout>/.ros-ws/setup.bash
# puts the checkout's .venv/bin on PATH (ros2, colcon, hapfi, python), the venv on AMENT_PREFIX_PATH (the
# ROS 2 wheels live there), and sources the colcon workspace: vision_msgs, composition_interfaces and this
# checkout's hapfi_ros (ros2 run hapfi_ros planner, ros2 launch hapfi_ros replay.launch.py).
_hapfi_ws="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
_hapfi_venv="$(dirname "$_hapfi_ws")/.venv"
case ":${PATH:-}:" in *":$_hapfi_venv/bin:"*) ;; *) export PATH="$_hapfi_venv/bin${PATH:+:$PATH}" ;; esac
# Before the workspace: its setup puts its own packages in front of what AMENT_PREFIX_PATH holds.
case ":${AMENT_PREFIX_PATH:-}:" in
    *":$_hapfi_venv:"*) ;;
    *) export AMENT_PREFIX_PATH="$_hapfi_venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
export ROS_VERSION="${ROS_VERSION:-2}" ROS_PYTHON_VERSION="${ROS_PYTHON_VERSION:-3}" ROS_DISTRO="${ROS_DISTRO:-jazzy}"
# colcon's setup reads unset variables: let it, also in a shell that runs with `set -u`.
case $- in *u*) _hapfi_nounset=1; set +u ;; *) _hapfi_nounset= ;; esac
# shellcheck disable=SC1091
source "$_hapfi_ws/install/setup.bash"
if [ -n "$_hapfi_nounset" ]; then set -u; fi
# Where LD_LIBRARY_PATH was unset, the workspace's setup leaves an empty entry (the current folder) at its end.
if [ -n "${LD_LIBRARY_PATH:-}" ]; then export LD_LIBRARY_PATH="${LD_LIBRARY_PATH%:}"; fi
unset _hapfi_ws _hapfi_venv _hapfi_nounset
