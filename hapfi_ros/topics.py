"""The topic names (docs/design.md §3), shared by the nodes, the plan recorder, the launch file and the tests.

All are relative, so ``--ros-args -r <name>:=...`` remaps them and ``-r __ns:=/robot1`` puts a whole
robot's set in its namespace; only ``/diagnostics`` is absolute, as ROS diagnostics aggregators expect.
"""

CAMERA = "camera/image_raw"
DETECTIONS = "detections"
INSTRUCTION = "instruction"
EXECUTED = "hapfi/executed"
SUBGOAL = "hapfi/subgoal"
#: What the planner saw at its last step and what it made of it (drawn only while subscribed).
DEBUG_IMAGE = "hapfi/debug_image"
#: Episode metadata (player and bags only).
EPISODE = "alfred/episode"
#: The expert's sub-goal of each step, in episode bags and recorded plan bags.
EXPERT_SUBGOAL = "alfred/expert_subgoal"
#: The outcome of each closed-loop episode (``alfred_sim`` and its plan bags).
OUTCOME = "alfred/outcome"
DIAGNOSTICS = "/diagnostics"
