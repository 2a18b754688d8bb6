"""The QoS profiles of the planner's topics, shared by the nodes, the tests and the benchmarks, and the
event callbacks that log an incompatible QoS (the most common reason a ROS user sees nothing arrive)."""

from __future__ import annotations

from typing import Any

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def camera_subscription(reliability: ReliabilityPolicy) -> QoSProfile:
    """The planner's camera subscription: the two newest frames, reliable (the default: best effort loses
    large frames, docs/debug_image.md) or best effort (for a driver that publishes best effort)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=reliability)


def instruction_subscription(durability: DurabilityPolicy) -> QoSProfile:
    """The planner's instruction subscription: transient local (hears the latched instruction) or volatile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=durability)


def detections_subscription(reliability: ReliabilityPolicy) -> QoSProfile:
    """The planner's detections subscription: the last 10, reliable or best effort (a best-effort detector)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=reliability)


#: Detections and diagnostics.
RELIABLE = detections_subscription(ReliabilityPolicy.RELIABLE)
#: Instruction and alfred/episode: a late subscriber (a restarted planner) still gets the last one.
LATCHED = instruction_subscription(DurabilityPolicy.TRANSIENT_LOCAL)
#: A camera publisher, and hapfi/debug_image's: reliable serves both best-effort and reliable subscriptions;
#: only the newest frames.
CAMERA_PUBLISHER = camera_subscription(ReliabilityPolicy.RELIABLE)
#: hapfi/executed and hapfi/subgoal, at both ends: none is lost or overwritten, also when reports come in
#: a burst faster than inference (the 400-report flood test). The DDS resource limits bound the queue, and
#: a keep-all writer blocks when they are reached.
EVERY_MESSAGE = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)


def subscription_events(logger: Any, topic: str, parameter: str | None = None) -> SubscriptionEventCallbacks:
    """Log an error when a publisher of ``topic`` (the full name) offers a QoS this subscription cannot use,
    naming the ``parameter`` that fixes it."""
    hint = f" (set the {parameter} parameter to match the publisher)" if parameter else ""

    def incompatible(info) -> None:
        logger.error(f"incompatible QoS on {topic}: a publisher offers a QoS this subscription cannot use "
                     f"(policy id {info.last_policy_kind}, {info.total_count} so far); no messages will arrive{hint}")

    return SubscriptionEventCallbacks(incompatible_qos=incompatible)


def publisher_events(logger: Any, topic: str) -> PublisherEventCallbacks:
    """Log an error when a subscriber of ``topic`` (the full name) asks for a QoS this publisher does not offer."""

    def incompatible(info) -> None:
        logger.error(f"incompatible QoS on {topic}: a subscriber requests a QoS this reliable publisher does not "
                     f"offer (policy id {info.last_policy_kind}); it hears nothing")

    return PublisherEventCallbacks(incompatible_qos=incompatible)
