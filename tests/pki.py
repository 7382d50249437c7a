"""Test certificates for mutual TLS between hosts (openssl): a CA and one certificate per host.

Each host's certificate names the host (CN) and its address (subjectAltName IP), since Zenoh checks
the name of the host it connects to (``verify_name_on_connect``).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path


def available() -> str | None:
    return None if shutil.which("openssl") else "needs openssl to make test certificates"


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, text=True)


def make_pki(folder: Path, hosts: dict[str, str], ca_name: str = "aosim-test-ca") -> Path:
    """``folder``/ca.pem and ``folder``/<host>.pem, <host>.key for each {host: ip address}."""
    folder.mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl(
        "req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "30", "-subj", f"/CN={ca_name}", cwd=folder
    )
    for host, address in hosts.items():
        _openssl("req", *ec, "-keyout", f"{host}.key", "-out", f"{host}.csr", "-subj", f"/CN={host}", cwd=folder)
        (folder / f"{host}.ext").write_text(
            f"subjectAltName=IP:{address}\nbasicConstraints=CA:FALSE\n"
            "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n"
        )
        _openssl(
            "x509",
            "-req",
            "-in",
            f"{host}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            f"{host}.pem",
            "-days",
            "30",
            "-extfile",
            f"{host}.ext",
            cwd=folder,
        )
        (folder / f"{host}.key").chmod(0o600)
    return folder
