"""The code blocks of README.md and docs/*.md run (README.md, "Documentation").

* A ```` ```sh ```` block runs in bash, in a fresh temporary directory, with this venv's
  ``formation`` first on PATH; every ``formation simulate`` and ``formation run`` in it gets
  ``--set run.T=0.3`` right after its subcommand (a ``--set run.T=...`` of the block's own comes
  later and wins). It must exit 0, without a traceback.
* A ```` ```python ```` block runs as it is, in a subprocess, in a temporary directory.
* A block right after a line ``<!-- doc-test: skip (REASON) -->`` is not run here; REASON says
  why and where it is tested instead (the hand-started follower of docs/multi-host.md: below).
* Blocks without a language, or ``text`` / ``toml``, are output, diagrams or file excerpts.

Every block is a test of its own, named by file and line.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.helpers import no_orphans  # noqa: F401  (autouse: no process left behind)

pytestmark = pytest.mark.docs

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHORT_T = "0.3"
SKIP = re.compile(r"<!-- doc-test: skip \((?P<why>[^)]+)\) -->\s*$")
FENCE = re.compile(r"^```(?P<lang>[\w-]*)\n(?P<body>.*?)^```\s*$", re.DOTALL | re.MULTILINE)
RUNS = re.compile(r"\bformation (simulate|run)\b")


@dataclass(frozen=True)
class Block:
    path: Path
    line: int
    lang: str
    body: str
    skip: str | None

    @property
    def name(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def blocks() -> list[Block]:
    out = []
    for path in DOCS:
        text = path.read_text()
        for m in FENCE.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
            skip = SKIP.match(before)
            out.append(
                Block(
                    path,
                    line,
                    m.group("lang"),
                    m.group("body"),
                    skip.group("why") if skip else None,
                )
            )
    return out


ALL = blocks()
RUNNABLE = [b for b in ALL if b.lang in ("sh", "python") and b.skip is None]


def shortened(body: str) -> str:
    """Every ``formation simulate|run`` with ``--set run.T=0.3`` right after the subcommand."""
    return RUNS.sub(lambda m: f"{m.group(0)} --set run.T={SHORT_T}", body)


def test_the_docs_have_blocks_and_every_skip_says_why() -> None:
    """The blocks not run here are few, each with its reason and where it is tested instead."""
    assert len(RUNNABLE) >= 10, [b.name for b in RUNNABLE]
    skipped = [b for b in ALL if b.skip is not None]
    # 18: the soak, a killed recorder's repair, a segmented run, node's readers, the firewall cut
    # and a Dask cluster's workers joined the older skips; each names the test that runs it instead
    assert len(skipped) <= 18, [b.name for b in skipped]
    for b in skipped:
        assert b.lang in ("sh", "python") and len(b.skip) > 20, (b.name, b.skip)
    # a skip marker that does not sit right above a block is a mistake
    marked = sum(len(SKIP.findall(line)) for p in DOCS for line in p.read_text().splitlines())
    assert marked == sum(1 for b in ALL if b.skip is not None)


def test_the_readme_lists_every_page_of_docs() -> None:
    """README.md's "Documentation" names every page of docs/ (and CONTRIBUTING.md)."""
    readme = (ROOT / "README.md").read_text()
    listed = readme.split("## Documentation", 1)[1].split("\n## ", 1)[0]
    pages = [p.relative_to(ROOT).as_posix() for p in sorted((ROOT / "docs").glob("*.md"))]
    missing = [p for p in [*pages, "CONTRIBUTING.md"] if f"]({p})" not in listed]
    assert not missing, f"README.md's documentation list lacks {missing}"


@pytest.mark.parametrize("block", RUNNABLE, ids=[b.name for b in RUNNABLE])
def test_block_runs(block: Block, tmp_path: Path) -> None:
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        "MPLBACKEND": "Agg",
    }
    if block.lang == "sh":
        cmd = ["bash", "-e", "-o", "pipefail", "-c", shortened(block.body)]
    else:
        cmd = [sys.executable, "-c", block.body]
    proc = subprocess.run(
        cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240, check=False
    )
    assert proc.returncode == 0, (
        f"{block.name} exited {proc.returncode}:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    )
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]


def test_the_hand_started_follower_of_multi_host_is_what_the_run_prints(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """docs/multi-host.md's TLS example cannot run here (several machines; tests/test_multihost.py
    runs the real thing in network namespaces): its hand-start command must be, flag for flag,
    what the orchestrator prints for that placement (recorded: the recorder's endpoint too)."""
    from formation.contract.hosts import Host, Inventory
    from formation.orchestrator.certs import make_certs
    from formation.orchestrator.network import plan_network
    from formation.orchestrator.placement import Placement
    from formation.transport.options import ZenohOptions

    monkeypatch.chdir(tmp_path)
    make_certs(
        "certs/", ["lab1=10.0.0.1", "lab2=10.0.0.2", "lab3=10.0.0.3"], days=1
    )  # as the doc's step

    text = (ROOT / "docs" / "multi-host.md").read_text()
    m = re.search(r"^(formation agent --id 5 --run RUN (?:[^\n]*\\\n)*[^\n#]*)", text, re.MULTILINE)
    assert m, "the hand-start example is not in docs/multi-host.md"
    documented = " ".join(m.group(1).replace("\\\n", " ").split())
    machines = {
        name: Host(name=name, address=f"10.0.0.{i}", local=i == 1)
        for i, name in enumerate(("lab1", "lab2", "lab3"), start=1)
    }
    inventory = Inventory(
        machines=machines,
        world="lab1",
        leader="lab1",
        followers={1: "lab2", 2: "lab2", 3: "lab3", 4: "lab3", 5: "manual"},
        port=7447,
    )
    edges = [
        (1, 2),
        (1, 3),
        (2, 3),
        (2, 4),
        (3, 5),
        (4, 5),
    ]  # paper-example-1's graph: 5 hears 3 and 4
    plan = plan_network(
        ZenohOptions(tls_dir="certs/"),
        Placement(inventory, manual_flag=(5,)),
        recorder=True,
        followers=range(1, 6),
        edges=edges,
    )
    printed = plan.manual_command("RUN", 5, 120.0, ("--wait-recorder",))  # a hand join's deadline
    # the run prints --tls made absolute (issue 15): the doc writes it as the user typed it
    # (issue 25) it names --tls-host, a placeholder for a machine the inventory does not know
    # (manual = [5]): the doc's follower 5 runs on lab3
    assert "--tls-host HOST" in printed, printed
    printed = printed.replace(f"--tls {Path('certs').resolve()}", "--tls certs/").replace(
        "--tls-host HOST", "--tls-host lab3"
    )
    assert documented == " ".join(printed.split()), (documented, printed)
