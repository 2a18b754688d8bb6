"""The rclpy nodes: ``planner`` (hapfi_planner), ``alfred_player`` and ``alfred_sim``, thin shells over plain objects.

Before torch loads: libgomp's worker threads spin for about a millisecond after every parallel region
by default (GOMP_SPINCOUNT 300,000). On a two-core machine that spinning takes the core DDS needs to
deliver the next message; a shorter spin cuts the planner's ROS overhead with no slower inference
(benchmarks/README.md, ROS overhead, has the figures). Set GOMP_SPINCOUNT yourself to override.
"""

import os

os.environ.setdefault("GOMP_SPINCOUNT", "100000")
