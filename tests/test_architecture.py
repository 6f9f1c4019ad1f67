"""The layers of docs/architecture.md hold: import-linter's contracts pass, and a follower
process loads only the contract, the transport and agent/ (no numpy, no other node, no
simulation, analysis, orchestration or CLI module)."""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FORBIDDEN_IN_A_FOLLOWER = (
    "numpy",
    "world",
    "leader",
    "recorder",
    "simulation",
    "analysis",
    "orchestrator",
)

# Runs the given module as __main__ with the given argv, then prints every module it loaded.
PROBE = """
import json, runpy, sys
mod, argv = sys.argv[1], sys.argv[2:]
sys.argv = [mod, *argv]
code = 0
try:
    runpy.run_module(mod, run_name="__main__", alter_sys=True)
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}), file=sys.__stdout__)
"""


def lint_imports() -> str:
    exe = Path(sys.executable).with_name("lint-imports")
    found = str(exe) if exe.exists() else shutil.which("lint-imports")
    assert found, "lint-imports (import-linter) is not installed: pip install -e '.[test]'"
    return found


@pytest.mark.lint
def test_import_linter_contracts_are_kept() -> None:
    res = subprocess.run(
        [lint_imports(), "--no-cache"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert "0 broken" in res.stdout, res.stdout[-2000:]


def loaded_by(module: str, *argv: str) -> set[str]:
    res = subprocess.run(
        [sys.executable, "-c", PROBE, module, *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
        check=False,
    )
    last = res.stdout.strip().splitlines()[-1]
    return set(json.loads(last)["modules"])


def layer_of(module: str) -> str:
    """'agent' for 'formation.agent.law'; the top-level name for anything else ('numpy')."""
    parts = module.split(".")
    return parts[1] if parts[0] == "formation" and len(parts) > 1 else parts[0]


def top_levels(modules: set[str]) -> set[str]:
    return {layer_of(m) for m in modules}


@pytest.mark.processes
@pytest.mark.parametrize(
    "argv",
    [
        ("formation.agent", "--help"),
        # a follower that starts and gives up joining: everything it imports on the way to its loop
        (
            "formation.agent",
            "--id",
            "1",
            "--run",
            "arch-test-00000000",
            "--connect",
            "tcp/127.0.0.1:9",
            "--join-timeout",
            "0.3",
        ),
        ("formation.cli", "agent", "--help"),
    ],
    ids=[
        "python -m formation.agent --help",
        "python -m formation.agent (joining)",
        "formation agent --help",
    ],
)
def test_a_follower_loads_no_numpy_and_no_other_layer(argv: tuple[str, ...]) -> None:
    loaded = loaded_by(*argv)
    assert "formation.agent.process" in loaded and "formation.agent.law" in loaded, sorted(loaded)
    bad = sorted(top_levels(loaded) & set(FORBIDDEN_IN_A_FOLLOWER))
    assert not bad, (
        f"{' '.join(argv)} loaded {bad}: "
        + ", ".join(sorted(m for m in loaded if layer_of(m) in bad))[:800]
    )


@pytest.mark.processes
def test_importing_an_orchestrator_submodule_loads_nothing_else() -> None:
    code = "import json, sys, formation.orchestrator.launch; print(json.dumps(sorted(sys.modules)))"
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    loaded = set(json.loads(res.stdout))
    assert "formation.orchestrator.launch" in loaded, res.stderr
    others = sorted(
        m for m in loaded if layer_of(m) in ("simulation", "analysis", "agent", "world", "leader")
    )
    assert not others, others
    assert "formation.orchestrator.api" not in loaded


@pytest.mark.processes
def test_the_api_still_loads_on_first_use() -> None:
    code = (
        "import formation.orchestrator, sys; "
        "assert 'formation.orchestrator.api' not in sys.modules; "
        "from formation.orchestrator import simulate, run, RunResult; print(simulate.__module__)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0 and res.stdout.strip() == "formation.orchestrator.api", res.stderr


# Zenoh's session API above the transport: import-linter sees imports, not calls, so this walks
# the code. Outside transport/, no module imports zenoh, names zenoh.open, or declares a publisher,
# subscriber, queryable or liveliness token itself: it calls transport/session.py (or an
# EventQueue). tests/ is not walked: a test probes a run from outside, with its own sessions.
ZENOH_DECLARES = (
    "declare_subscriber",
    "declare_publisher",
    "declare_queryable",
    "declare_token",
    "liveliness",
)
# Files still allowed to call zenoh themselves until their refactor moves them to transport's
# functions (none now: every layer above the transport goes through it).
ZENOH_ALLOWED: tuple[str, ...] = ()


def zenoh_uses(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, what) for each use of zenoh's API that belongs in transport/."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [
                (node.lineno, f"import {a.name}")
                for a in node.names
                if a.name.split(".")[0] == "zenoh"
            ]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "zenoh":
            found.append((node.lineno, f"from {node.module} import ..."))
        elif (
            isinstance(node, ast.Attribute)
            and node.attr == "open"
            and isinstance(node.value, ast.Name)
            and node.value.id == "zenoh"
        ):
            found.append((node.lineno, "zenoh.open"))
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr in ZENOH_DECLARES
        ):
            found.append((node.lineno, f".{node.func.attr}(...)"))
    return sorted(found)


def source_files() -> list[Path]:
    """Every Python file of the layers (the folders ``formation/`` links to), but transport/."""
    layers = [p.resolve() for p in (ROOT / "formation").iterdir() if p.is_symlink() and p.is_dir()]
    assert any(p.name == "transport" for p in layers), layers
    return sorted(f for layer in layers if layer.name != "transport" for f in layer.rglob("*.py"))


@pytest.mark.lint  # a walk of the checkout's layers (through formation/'s links), as a linter
def test_only_the_transport_calls_zenoh() -> None:
    uses = {
        f.relative_to(ROOT).as_posix(): zenoh_uses(ast.parse(f.read_text(), str(f)))
        for f in source_files()
    }
    bad = [
        f"{path}:{line}: {what}"
        for path, found in sorted(uses.items())
        if path not in ZENOH_ALLOWED
        for line, what in found
    ]
    assert not bad, "zenoh used outside transport/ (use transport/session.py):\n" + "\n".join(bad)
    stale = [path for path in ZENOH_ALLOWED if not uses.get(path)]
    assert not stale, f"{stale} no longer call zenoh: remove them from ZENOH_ALLOWED"


@pytest.mark.fast
def test_the_zenoh_walk_sees_each_kind_of_use() -> None:
    code = (
        "import zenoh\nfrom zenoh import Config\ns = zenoh.open(c)\ns.declare_subscriber('k', f)\n"
        "s.declare_publisher('k')\ns.declare_queryable('k', f)\ns.liveliness().declare_token('k')\n"
        "declare_publisher(s, 'k')  # transport's own function: fine\n"
    )
    assert [what for _, what in zenoh_uses(ast.parse(code))] == [
        "import zenoh",
        "from zenoh import ...",
        "zenoh.open",
        ".declare_subscriber(...)",
        ".declare_publisher(...)",
        ".declare_queryable(...)",
        ".declare_token(...)",
        ".liveliness(...)",
    ]
