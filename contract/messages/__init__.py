"""Every message of a run, one module per job (import from the module itself; this package
re-exports nothing):

* ``wire``: the msgpack framing, the common header (``ver``, ``type``, ``k``, ``seq``, ``src``),
  the schema version, :class:`~formation.contract.messages.wire.MessageError`, and the checks
  every decoder shares (the sender, vectors, rows, numbers, ids);
* ``lockstep``: the messages of a tick: ``inbox``, ``out`` / ``hello`` / ``stall``, ``nbr``,
  ``leader``, ``clock``;
* ``control``: the control plane: the scenario reply, ``progress``, ``event``, ``fault`` /
  ``fault_done``, ``heartbeat``, ``bye``, ``builds``;
* ``recording``: what only the recording uses: the world's state of a tick (``WorldState``) and
  its relay of a tick's lockstep messages.

Which key each travels on: ``contract/keys.py``; who sends what when: docs/architecture.md.
"""
