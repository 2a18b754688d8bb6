"""The ROS messages the nodes publish, built from plain values (what they read is parsed in ``ros_io``), and
``vision_msgs``, which only some machines have."""

from __future__ import annotations

from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import Image

from hapfi_ros.errors import InvalidInput
from hapfi_ros.ros_io import NS_PER_S

#: How detections travel on ``detections``: their JSON in a std_msgs/String, or vision_msgs/Detection2DArray.
DETECTIONS_FORMATS = ("json", "vision_msgs")
VISION_MSGS_MISSING = ("vision_msgs is not installed here: apt install ros-jazzy-vision-msgs on a ROS machine "
                       "(on a pip-only one: make ros-tools, then source .ros-ws/setup.bash)")


def import_vision_msgs() -> Any:
    """The ``vision_msgs.msg`` module, or InvalidInput saying how to install it."""
    try:
        import vision_msgs.msg
    except ImportError:
        raise InvalidInput(VISION_MSGS_MISSING) from None
    return vision_msgs.msg


def set_stamp(message: Any, stamp_ns: int) -> None:
    """Set ``message.header.stamp`` to ``stamp_ns`` (bag or sensor time)."""
    message.header.stamp.sec, message.header.stamp.nanosec = divmod(int(stamp_ns), NS_PER_S)


def image_message(rgb: np.ndarray, stamp_ns: int, encoding: str = "rgb8", frame_id: str = "camera") -> Image:
    """A ``sensor_msgs/Image`` of an (H, W, C) uint8 array."""
    height, width = rgb.shape[:2]
    message = Image(height=height, width=width, encoding=encoding, step=rgb[0].size,
                    data=np.ascontiguousarray(rgb, dtype=np.uint8).tobytes())
    set_stamp(message, stamp_ns)
    message.header.frame_id = frame_id
    return message


def diagnostic_array(name: str, message: str, values: dict[str, Any], degraded: bool, stamp: Any) -> DiagnosticArray:
    """One ``/diagnostics`` status: WARN when ``degraded``, else OK; every value as text."""
    status = DiagnosticStatus(level=DiagnosticStatus.WARN if degraded else DiagnosticStatus.OK, name=name,
                              hardware_id="hapfi", message=message,
                              values=[KeyValue(key=key, value=str(value)) for key, value in values.items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array


def detection2d_array(detections: dict[str, Any], stamp_ns: int) -> Any:
    """The ``vision_msgs/Detection2DArray`` of a detections JSON message, stamped ``stamp_ns``:
    one hypothesis per box (``class_id`` = label), the box as center and size in pixels."""
    vision = import_vision_msgs()
    array = vision.Detection2DArray()
    set_stamp(array, stamp_ns)
    array.header.frame_id = detections.get("frame_id", "camera")
    for box in detections["detections"]:
        x_min, y_min, x_max, y_max = (float(value) for value in box["bbox"])
        result = vision.ObjectHypothesisWithPose()
        result.hypothesis.class_id, result.hypothesis.score = box["label"], float(box.get("score", 1.0))
        detection = vision.Detection2D(header=array.header, results=[result])
        detection.bbox.center.position.x, detection.bbox.center.position.y = (x_min + x_max) / 2, (y_min + y_max) / 2
        detection.bbox.size_x, detection.bbox.size_y = x_max - x_min, y_max - y_min
        array.detections.append(detection)
    return array
