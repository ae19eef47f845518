"""TLS credentials for the servers, with the operator's mistakes named before gRPC sees them.

gRPC reports a bad certificate/key pair only as "Failed to bind to address", so both PEM files are
checked first with ``ssl`` (each holds what its flag says, the key belongs to the certificate);
each failure is a ``ValueError`` naming the flag and the file.
"""

from __future__ import annotations

import os
import pathlib
import ssl

import grpc

_CERTIFICATE_MARK = "-----BEGIN CERTIFICATE-----"
_KEY_MARK = "PRIVATE KEY-----"


def _read_pem(path: str | os.PathLike[str], flag: str) -> str:
    file = pathlib.Path(path)
    if not file.is_file():
        raise ValueError(f"{flag} {file}: no such file")
    return file.read_bytes().decode("ascii", errors="replace")


def check_tls_files(cert_path: str | os.PathLike[str], key_path: str | os.PathLike[str]) -> None:
    """Raise ``ValueError`` naming the problem unless ``cert_path`` and ``key_path`` are a PEM
    certificate (chain) and its private key."""
    cert, key = _read_pem(cert_path, "--tls-cert"), _read_pem(key_path, "--tls-key")
    if _CERTIFICATE_MARK not in cert and _KEY_MARK in cert and _CERTIFICATE_MARK in key:
        raise ValueError(
            f"--tls-cert {cert_path} holds a private key and --tls-key {key_path} a certificate: the two are swapped"
        )
    if _CERTIFICATE_MARK not in cert:
        raise ValueError(f"--tls-cert {cert_path}: no PEM certificate ('{_CERTIFICATE_MARK}') in the file")
    if _KEY_MARK not in key:
        raise ValueError(f"--tls-key {key_path}: no PEM private key ('-----BEGIN ... {_KEY_MARK}') in the file")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        context.load_cert_chain(certfile=str(cert_path), keyfile=str(key_path))
    except ssl.SSLError as exc:
        reason = exc.reason or str(exc)
        if "MISMATCH" in str(reason).upper():
            raise ValueError(f"--tls-key {key_path} is not the private key of --tls-cert {cert_path}") from None
        raise ValueError(f"--tls-cert {cert_path} / --tls-key {key_path}: not a usable pair ({reason})") from None


def server_credentials(cert_path: str | os.PathLike[str], key_path: str | os.PathLike[str]) -> grpc.ServerCredentials:
    """gRPC server credentials of a checked certificate and key (see :func:`check_tls_files`)."""
    check_tls_files(cert_path, key_path)
    return grpc.ssl_server_credentials([(pathlib.Path(key_path).read_bytes(), pathlib.Path(cert_path).read_bytes())])
