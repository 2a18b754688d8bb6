"""hapfi_ros: HAPFI, a history-aware next-sub-goal planner, on ROS 2 topics."""

__version__ = "0.1.0"
