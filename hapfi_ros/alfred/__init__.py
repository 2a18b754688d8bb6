"""ALFRED data: json_2.1.0 trajectories, synthetic rendering and episode bags."""
