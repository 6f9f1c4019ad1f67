"""``formation certs DIR --host NAME=ADDRESS ...``: a throwaway CA and one bundle per host.

``DIR/ca.pem`` and ``DIR/ca-key.pem`` are the CA (its key never leaves the machine it was made
on); ``DIR/NAME/`` is host NAME's bundle: ``ca.pem``, ``NAME.pem`` (its certificate, subject
CN=NAME) and ``NAME-key.pem`` (its key), the only files to copy to that host
(docs/multi-host.md). Each host's certificate carries its address as subjectAltName (an IP or a
DNS name), because Zenoh checks the name it connects to against it. Keys are EC P-256. Made
with the openssl command-line tool; the commands are those of docs/multi-host.md.
"""

from __future__ import annotations

import ipaddress
import shutil
import subprocess
from pathlib import Path

from formation.contract.errors import UserError


def _openssl(args: list[str], cwd: Path) -> None:
    proc = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise UserError(f"openssl {' '.join(args[:2])} failed: {last}")


def make_certs(directory: str, hosts: list[str], days: int = 30) -> list[Path]:
    if shutil.which("openssl") is None:
        raise UserError(
            "formation certs needs the openssl command (Debian: apt-get install openssl)"
        )
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    parsed = []
    for item in hosts:
        name, sep, address = item.partition("=")
        if not sep or not name or not address or "/" in name:
            raise UserError(f"--host {item!r}: expected NAME=ADDRESS, e.g. lab1=10.0.0.1")
        parsed.append((name, address))
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    if not (out / "ca.pem").exists():
        _openssl(
            [
                "req",
                "-x509",
                *ec,
                "-keyout",
                "ca-key.pem",
                "-out",
                "ca.pem",
                "-days",
                str(days),
                "-subj",
                "/CN=formation throwaway CA",
            ],
            out,
        )
    written = [out / "ca.pem"]
    for name, address in parsed:
        bundle = out / name
        bundle.mkdir(exist_ok=True)
        try:
            ipaddress.ip_address(address)
            san = f"IP:{address}"
        except ValueError:
            san = f"DNS:{address}"
        (bundle / f"{name}.ext").write_text(
            f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
            "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n"
        )
        _openssl(
            [
                "req",
                *ec,
                "-keyout",
                f"{name}-key.pem",
                "-out",
                f"{name}.csr",
                "-subj",
                f"/CN={name}",
            ],
            bundle,
        )
        _openssl(
            [
                "x509",
                "-req",
                "-in",
                f"{name}.csr",
                "-CA",
                "../ca.pem",
                "-CAkey",
                "../ca-key.pem",
                "-CAcreateserial",
                "-CAserial",
                "../ca.srl",
                "-out",
                f"{name}.pem",
                "-days",
                str(days),
                "-extfile",
                f"{name}.ext",
            ],
            bundle,
        )
        for tmp in (f"{name}.csr", f"{name}.ext"):
            (bundle / tmp).unlink(missing_ok=True)
        (bundle / f"{name}-key.pem").chmod(0o600)
        (bundle / "ca.pem").write_bytes((out / "ca.pem").read_bytes())
        written += [bundle / "ca.pem", bundle / f"{name}.pem", bundle / f"{name}-key.pem"]
    return written
