"""Files shipped with the package by name (``paper-example-1``, ``cp-loss``) or given as a path:
one resolver for scenarios and campaigns."""

from __future__ import annotations

import difflib
from collections.abc import Callable
from pathlib import Path


def shipped_names(directory: Path) -> list[str]:
    """The names of the ``.toml`` files shipped in ``directory``."""
    return sorted(p.stem for p in directory.glob("*.toml"))


def resolve_shipped(
    name_or_path: str | Path,
    directory: Path,
    what: str,
    error: Callable[[str, str, str], Exception],
) -> Path:
    """A path as given (it must be a file), or the shipped ``what`` ("scenario", "campaign") of
    that name in ``directory``; otherwise ``error(source, where, message)`` is raised, naming the
    closest shipped name and all of them."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists() or "/" in str(name_or_path):
        if not path.is_file():
            raise error(str(path), "(file)", "no such file")
        return path
    shipped = directory / f"{name_or_path}.toml"
    if shipped.is_file():
        return shipped
    names = shipped_names(directory)
    close = difflib.get_close_matches(str(name_or_path), names, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    raise error(
        str(name_or_path),
        f"({what})",
        f"neither a file nor a shipped {what}{hint}; shipped: {', '.join(names)}",
    )
