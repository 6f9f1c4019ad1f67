"""The ``formation`` command line: one module per command family, each loaded only when used."""
