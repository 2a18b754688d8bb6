"""The rclpy nodes: ``planner`` (hapfi_planner) and ``alfred_player``, thin shells over plain objects."""
