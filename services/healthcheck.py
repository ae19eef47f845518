"""Container health check: ``python -m homer.services.healthcheck HOST:PORT [SERVICE] [--tls-ca PEM]``.

Exits 0 when the server's ``grpc.health.v1`` service answers SERVING within the timeout, else 1,
printing ``SERVING`` or ``NOT SERVING: <why>`` (which says so when the server speaks TLS and
``--tls-ca`` is missing). Needs no token; imports only grpcio and the standard library.
"""

from __future__ import annotations

import argparse
import pathlib
import socket
import ssl
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def speaks_tls(address: str, timeout_s: float = 2.0) -> bool:
    """Whether a TLS handshake with ``address`` (``host:port``) succeeds, certificate unchecked."""
    host, _, port = address.rpartition(":")
    context = ssl.create_default_context()
    context.check_hostname = False
    context.verify_mode = ssl.CERT_NONE
    context.set_alpn_protocols(["h2"])
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s) as raw:
            with context.wrap_socket(raw, server_hostname=host.strip("[]") or None):
                return True
    except (OSError, ValueError):
        return False


def diagnose(address: str, service: str = "", timeout_s: float = 3.0, tls_ca_path: str | None = None) -> str:
    """``""`` when ``service`` ("" = the whole server) at ``address`` reports SERVING, else why not."""
    if tls_ca_path is None:
        channel = grpc.insecure_channel(address)
    else:
        credentials = grpc.ssl_channel_credentials(root_certificates=pathlib.Path(tls_ca_path).read_bytes())
        channel = grpc.secure_channel(address, credentials)
    with channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout_s
            )
        except grpc.RpcError as exc:
            if tls_ca_path is None and exc.code() == grpc.StatusCode.UNAVAILABLE and speaks_tls(address, timeout_s):
                return f"{address} speaks TLS: pass --tls-ca ROOT.pem (the certificate that signed the server's)"
            return f"{exc.code().name}: {exc.details()}"
    if reply.status != health_pb2.HealthCheckResponse.SERVING:
        return f"the server reports {health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)}"
    return ""


def check(address: str, service: str = "", timeout_s: float = 3.0, tls_ca_path: str | None = None) -> bool:
    """Whether ``service`` ("" = the whole server) at ``address`` reports SERVING."""
    return diagnose(address, service, timeout_s, tls_ca_path) == ""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("address", help="HOST:PORT of the gRPC server")
    parser.add_argument("service", nargs="?", default="", help="service name to check (default: the whole server)")
    parser.add_argument("--timeout-s", type=float, default=3.0, help="deadline of the check in seconds")
    parser.add_argument("--tls-ca", default=None, help="PEM root certificate: check a TLS server over TLS")
    args = parser.parse_args(argv)
    problem = diagnose(args.address, args.service, args.timeout_s, args.tls_ca)
    print(f"NOT SERVING: {problem}" if problem else "SERVING")
    return 1 if problem else 0


if __name__ == "__main__":
    sys.exit(main())
