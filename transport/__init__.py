"""The transport: the only code that imports zenoh (``tests/test_architecture.py`` checks it).

``options`` (the Zenoh flags and the zenoh.Config they make), ``tls``, ``session`` (opening a
session; publishers, subscribers, tokens, liveliness subscribers, queryables), ``diagnosis`` (why
a connect failed), ``ports``, ``events`` (the event queue and the join wait), ``lifetime`` (dying
with the parent, stop signals), ``node`` (the node loop) and ``runtime`` (a node process's start,
scenario and main).
"""
