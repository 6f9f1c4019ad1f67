"""The link codes of a run: the state of a link at a tick, as the world decides it and as a
receiving follower applies it (``docs/faults.md``, the link model).

Codes 0-3 are the states of the trajectory's ``link_state`` (per edge and tick). An inbox carries
one code per graph neighbour of its follower: 0 when the neighbour's data of the tick (or of
tick k - n over a link delayed by n) reaches the law, else the cause it does not. Code 4 is an
inbox's only: a delayed link asks for data older than the run. ``CAUSE_NETWORK`` is no code of
the world's: it is the receiver's own cause, with ``run.links = "network"`` (``LINKS_NETWORK``),
for data that did not arrive in time. The two are both the string ``"network"``, one a cause of a
drop, the other a mode of ``run.links``: their names say which.
"""

from __future__ import annotations

UP, RANGE, FAULT, LOST = 0, 1, 2, 3
TOO_OLD = 4  # an inbox's code only: the data of tick k - n a delayed link asks for never existed
STATE_NAMES = {UP: "up", RANGE: "range", FAULT: "fault", LOST: "endpoint_lost"}
CAUSES = {RANGE: "range", FAULT: "fault", LOST: "endpoint_lost", TOO_OLD: "delay"}
# The receiver's cause of a drop: the data did not arrive within run.link_timeout_ms.
CAUSE_NETWORK = "network"
LINKS_EMULATED, LINKS_NETWORK = "emulated", "network"  # the modes of run.links
