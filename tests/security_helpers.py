"""Certificates and credentials for the transport security tests (not a test module): what
docs/distributed.md tells an operator to run, with the openssl CLI."""
from __future__ import annotations

import subprocess
from pathlib import Path


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


def make_ca(d: Path, name: str = "ca") -> tuple[Path, Path]:
    key, crt = d / f"{name}.key", d / f"{name}.crt"
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", f"/CN=rpf test {name}",
             "-keyout", str(key), "-out", str(crt))
    return crt, key


def make_server_cert(d: Path, ca: tuple[Path, Path], hosts: list[str], name: str = "server") -> tuple[Path, Path]:
    """A certificate signed by `ca` for `hosts` (DNS names or IP addresses)."""
    key, csr, crt, ext = (d / f"{name}.{x}" for x in ("key", "csr", "crt", "ext"))
    san = ",".join(("IP:" if h.replace(".", "").isdigit() else "DNS:") + h for h in hosts)
    ext.write_text(f"subjectAltName={san}\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={hosts[0]}", "-keyout", str(key), "-out", str(csr))
    _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]), "-CAcreateserial",
             "-days", "2", "-extfile", str(ext), "-out", str(crt))
    return crt, key


def make_credentials(d: Path, user: str, password: str, accepted: dict[str, str]) -> tuple[Path, Path]:
    """(password file, dictionary file) for one process."""
    pw, dictionary = d / f"{user}.password", d / f"{user}.users"
    pw.write_text(password + "\n")
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in accepted.items()))
    pw.chmod(0o600)
    dictionary.chmod(0o600)
    return pw, dictionary
