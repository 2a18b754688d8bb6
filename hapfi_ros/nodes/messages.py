"""The ROS messages the nodes publish, built from plain values (what they read is parsed in ``ros_io``)."""

from __future__ import annotations

from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import Image

from hapfi_ros.ros_io import NS_PER_S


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
