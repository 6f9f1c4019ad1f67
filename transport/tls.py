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
    """One line when host ``host``'s files are not in ``--tls DIR``: the three files that host
    needs (never the CA's key, nor ``DIR/ca.pem`` alone: the CA's own files stay where
    ``formation certs`` made them), and the command that copies its bundle from there (a new
    ``formation certs`` would make another CA, which the run's other hosts do not trust)."""
    files = tls_files(tls_dir, host)
    absent = [path for path in files.values() if not Path(path).is_file()]
    if not absent:
        return
    name = host or "local"
    bundle = Path(tls_dir) / name
    if not bundle.is_dir() and not (Path(tls_dir) / f"{name}.pem").is_file():
        what = f"no {bundle}/, nor {name}.pem in {tls_dir}"
    else:
        what = f"no {', '.join(absent)}"
    raise UserError(
        f"--tls {tls_dir}: host {name}'s bundle is not there ({what}): it "
        f"needs {bundle}/ holding ca.pem, {name}.pem and {name}-key.pem (or those three in "
        f"{tls_dir} itself); copy it from the host where 'formation certs' made the CA: "
        f"scp -r CA_HOST:{bundle} {tls_dir}/ (a new 'formation certs' would make another CA)"
        + ("" if host else "; a host other than 'local' needs --tls-host NAME")
    )
