"""Container health check: ``python -m services.healthcheck HOST:PORT [SERVICE] [--tls-ca PEM]``.

Exits 0 when the server's standard ``grpc.health.v1`` service answers SERVING within the
timeout, 1 otherwise. A server started with ``--tls-cert``/``--tls-key`` is checked over TLS
with ``--tls-ca`` (the root certificate that signed it; the certificate must name the host of
``HOST:PORT``). Health checks need no token. Used by ``docker-compose.yml``; imports only grpcio.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def check(address: str, service: str = "", timeout_s: float = 3.0, tls_ca_path: str | None = None) -> bool:
    """Whether ``service`` ("" = the whole server) at ``address`` reports SERVING."""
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
        except grpc.RpcError:
            return False
    return reply.status == health_pb2.HealthCheckResponse.SERVING


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("address", help="HOST:PORT of the gRPC server")
    parser.add_argument("service", nargs="?", default="", help="service name to check (default: the whole server)")
    parser.add_argument("--timeout-s", type=float, default=3.0, help="deadline of the check in seconds")
    parser.add_argument("--tls-ca", default=None, help="PEM root certificate: check a TLS server over TLS")
    args = parser.parse_args(argv)
    healthy = check(args.address, args.service, args.timeout_s, args.tls_ca)
    print("SERVING" if healthy else "NOT SERVING")
    return 0 if healthy else 1


if __name__ == "__main__":
    sys.exit(main())
