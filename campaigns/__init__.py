"""The shipped campaigns (``formation sweep NAME``): TOML files, package data like
``scenarios/``."""
