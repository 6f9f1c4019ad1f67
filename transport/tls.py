"""TLS: which certificate files a process presents (``--tls DIR``, ``--tls-host NAME``), and the
check that they are there (``formation certs`` makes them: ``orchestrator/certs.py``)."""

from __future__ import annotations

from pathlib import Path

from formation.contract.errors import UserError


def tls_files(tls_dir: str, host: str | None) -> dict[str, str]:
    """Host ``host``'s files in ``--tls DIR``: its bundle ``DIR/HOST/`` (what ``formation certs``
    writes, and what the orchestrator's host holds for every host), or ``DIR`` itself (a bundle
    copied to its host, or certificates side by side). ``host`` None: "local"."""
    name = host or "local"
    base = (
        Path(tls_dir) / name if (Path(tls_dir) / name / f"{name}.pem").is_file() else Path(tls_dir)
    )
    return {
        "ca": str(base / "ca.pem"),
        "cert": str(base / f"{name}.pem"),
        "key": str(base / f"{name}-key.pem"),
    }


def check_tls_dir(tls_dir: str, host: str | None) -> None:
    for what, path in tls_files(tls_dir, host).items():
        if not Path(path).is_file():
            raise UserError(
                f"--tls {tls_dir}: no {what} file {path} (make them with "
                f"'formation certs {tls_dir} --host {host or 'local'}=ADDRESS', and give "
                "--tls-host)"
            )
