"""The recorder node: every message of a run into ``run.mcap``, and the live Foxglove view."""
