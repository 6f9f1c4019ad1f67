"""The distribution installs one import name, ``formation``, that holds every package of the source
tree (subpackages too) and the data files the code reads: the packaging of pyproject.toml,
checked against the tree and against a real wheel."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from setuptools import find_packages

from formation.contract.version import PACKAGES

ROOT = Path(__file__).resolve().parents[1]
LAYERS = (*PACKAGES, "scenarios", "campaigns")  # the code layers and the data packages


def tree_packages() -> set[str]:
    """Every package of the source tree, as ``formation.<layer>...`` (the layers sit at the
    root)."""
    out = {"formation"}
    for layer in LAYERS:
        for init in (ROOT / layer).rglob("__init__.py"):
            out.add(".".join(("formation", *init.parent.relative_to(ROOT).parts)))
    return out


# a check of the checkout itself (its links): not of a staged copy (docs/testing.md)
@pytest.mark.lint
def test_every_package_of_the_tree_is_found_under_the_one_import_name() -> None:
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = set(find_packages(str(ROOT), include=conf["packages"]["find"]["include"]))
    assert tree_packages() <= found, sorted(tree_packages() - found)
    assert {
        "formation.contract.scenario",
        "formation.orchestrator.bench",
        "formation.recorder",
    } <= found
    assert {p.split(".")[0] for p in found} == {"formation"}, sorted(found)
    for layer in LAYERS:  # each link points at the layer of the same name at the root
        link = ROOT / "formation" / layer
        assert link.is_symlink() and link.resolve() == (ROOT / layer).resolve(), link


@pytest.mark.processes
def test_the_wheel_installs_only_formation_with_its_packages_and_data(tmp_path: Path) -> None:
    """A real wheel (pip, no build isolation: the machine has no network): its top-level names
    are ``formation`` and its dist-info, it holds every package as real files, and the data."""
    # from a copy of the tree (links kept): setuptools writes build/ into the tree it builds
    src = tmp_path / "src"
    shutil.copytree(
        ROOT,
        src,
        symlinks=True,
        ignore=shutil.ignore_patterns(
            ".git",
            ".venv",
            "build",
            "*.egg-info",
            "__pycache__",
            "runs",
            "sweeps",
            "mutants",
            ".pytest_cache",
        ),
    )
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = tmp_path.glob("*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"formation"}, sorted(tops)
    inits = {".".join(n.split("/")[:-1]) for n in names if n.endswith("/__init__.py")} | {
        "formation"
    }
    assert tree_packages() <= inits, sorted(tree_packages() - inits)
    assert "formation/recorder/foxglove-layout.json" in names
    assert "formation/scenarios/paper-example-1.toml" in names
    assert "formation/campaigns/cp-loss.toml" in names
    (entry,) = [n for n in names if n.endswith("entry_points.txt")]
    assert "formation = formation.cli.main:main" in zipfile.ZipFile(wheel).read(entry).decode()
