"""The QoS profiles of the planner's topics, shared by the nodes, the tests and the benchmarks."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: Detections, sub-goals, diagnostics.
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
#: Instruction and alfred/episode: a late subscriber (a restarted planner) still gets the last one.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: A camera publisher: reliable serves both best-effort and reliable subscriptions; only the newest frames.
CAMERA_PUBLISHER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)
#: hapfi/executed, at both ends: none is lost while the planner plans. With keep-last (depth 10, 100 and
#: 1000 were tried) the 10,000-frame soak lost reports now and then; the DDS resource limits bound the
#: queue, and a keep-all writer blocks when they are reached.
REPORTS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)


def camera_subscription(reliability: ReliabilityPolicy) -> QoSProfile:
    """The planner's camera subscription: the two newest frames, best effort (a robot's driver) or reliable."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=reliability)


def instruction_subscription(durability: DurabilityPolicy) -> QoSProfile:
    """The planner's instruction subscription: transient local (hears the latched instruction) or volatile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=durability)
