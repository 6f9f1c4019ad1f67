"""The progress display draws on stderr, with rich and with its fallback: stdout is the result's."""

from __future__ import annotations

import sys

import pytest

from formation.cli.progress import ProgressDisplay

pytestmark = pytest.mark.fast


def test_rich_progress_draws_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    import rich.progress  # noqa: F401  (the progress extra, in [test]; the fallback is below)

    with ProgressDisplay("run x", 0.01, enabled=True) as progress:
        assert progress._rich is not None and progress._rich.console.file is sys.stderr
        for k in range(0, 101, 10):
            progress(k, 100)
    assert capsys.readouterr().out == ""


def test_the_fallback_draws_on_stderr(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(
        sys.modules, "rich.progress", None
    )  # as without the extra: the import fails
    with ProgressDisplay("run x", 0.01, enabled=True) as progress:
        assert progress._rich is None
        progress(0, 100)
        progress(100, 100)
    out, err = capsys.readouterr()
    assert out == "" and "run x: tick 100/100" in err
