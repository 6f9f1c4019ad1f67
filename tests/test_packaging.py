"""A non-editable install holds every package of the source tree (subpackages too) and the data
files the code reads: the packaging of pyproject.toml, checked against the tree."""

from __future__ import annotations

import tomllib
from pathlib import Path

from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_of_the_tree_is_installed() -> None:
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = set(find_packages(str(ROOT), include=conf["packages"]["find"]["include"]))
    tree = {".".join(p.parent.relative_to(ROOT).parts) for p in ROOT.glob("*/**/__init__.py")
            if not p.parent.relative_to(ROOT).parts[0].startswith((".", "tests", "bench", "runs", "build"))}
    assert tree and tree <= found, sorted(tree - found)
    assert {"contract.scenario", "orchestrator.bench", "recorder"} <= found
    data = conf["package-data"]
    assert "foxglove-layout.json" in data["recorder"] and (ROOT / "recorder" / "foxglove-layout.json").is_file()
