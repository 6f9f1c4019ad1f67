"""The transport: the only code that imports zenoh (sessions, the inbox queue, the node runtime)."""
