"""``formation replay LOG --verify``: a run log checked from end to end, offline (docs/logs.md,
"Verifying a log").

Every message numbered without a gap and paired (an out with the inbox it answers), exactly the
steps the run was made of (every active follower at every tick), each follower's law re-run on
its recorded inputs, and the world's own code (``WorldCore``, ``LeaderCore``) re-run on the
recorded states: the inboxes, the link states, the step to the next state, the leader. Every
comparison is to the bit (the law's within ``tolerance``, default 0).

One job per module:

* ``checks``: the 13 checks' names in report order (``CHECKS``), their tally, the comparisons;
* ``pairing``: reading the log's streams, numbering and pairing them, their final counts
  (``pairing``, ``coverage``, ``sequence``, ``ends``, ``recording``, the activity ``states``);
* ``law``: the law re-run on the logged inputs (``law``, ``reports``), and ``law_inputs``;
* ``world``: the world's states, physics, link model and leader (``states``, ``controls``,
  ``integration``, ``inboxes``, ``links``, ``leader``);
* ``report``: the entry point ``verify`` and its result ``VerifyResult``.
"""

from formation.analysis.verify.checks import CHECKS
from formation.analysis.verify.law import law_inputs
from formation.analysis.verify.report import VerifyResult, verify

__all__ = ["CHECKS", "VerifyResult", "law_inputs", "verify"]
