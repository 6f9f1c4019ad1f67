"""Analysis: metrics of a trajectory, reading run logs, reports, replay and verification."""
