"""One way to build and run every HoMeR gRPC server (WBC, keypoints, policy).

``build_server``: a thread pool, the standard health service (open without a token, for probes),
reflection, raised message limits, an optional bearer token and TLS; ``translate_errors``: a
handler's ``ValueError`` is ``INVALID_ARGUMENT``, anything else ``INTERNAL``. ``ServerConfig`` and
the rest give every ``homer <service> serve`` the same options, logs and SIGINT/SIGTERM shutdown.
"""

from __future__ import annotations

import functools
import hmac
import logging
import os
import pathlib
import signal
import threading
from collections.abc import Callable, Sequence
from concurrent import futures
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from homer.services.tls import server_credentials
from homer_client.channel import DEFAULT_MAX_MESSAGE_BYTES, token_or_env

from homer.config_cli import option
from homer.logs import configure_logging as configure_command_logging

_LOGGER = logging.getLogger(__name__)

# Status details travel in HTTP/2 trailers (about 8 KiB by default); a longer message would turn
# the status into RESOURCE_EXHAUSTED "Stream removed", so details are cut to this length.
MAX_STATUS_DETAILS_CHARS = 1000
# Methods that answer without a token: probes need no secret and learn only whether the server is up.
OPEN_METHOD_PREFIXES: tuple[str, ...] = (f"/{health.SERVICE_NAME}/",)

AddServicerFn = Callable[[Any, grpc.Server], None]
Handler = TypeVar("Handler", bound=Callable[..., Any])
LogLevel = Literal["DEBUG", "INFO", "WARNING", "ERROR"]
# Log records go to stderr; stdout carries only the lines programs read (see serve_until_signalled).
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


# --------------------------------------------------------------------------- errors


def translate_errors(method: Handler) -> Handler:
    """Decorate a unary servicer method ``(self, request, context)``.

    ``ValueError`` -> ``INVALID_ARGUMENT`` with the exception's message (bad input, the
    caller's fault); any other exception -> ``INTERNAL`` with ``"<type>: <message>"`` and a
    logged traceback. A status the handler set itself with ``context.abort`` passes unchanged.
    """

    @functools.wraps(method)
    def wrapper(self: Any, request: Any, context: grpc.ServicerContext) -> Any:
        try:
            return method(self, request, context)
        except ValueError as exc:
            if _already_aborted(context):
                raise
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, status_details(str(exc) or type(exc).__name__))
        except Exception as exc:
            if _already_aborted(context):
                raise
            _LOGGER.exception("%s failed", method.__qualname__)
            context.abort(grpc.StatusCode.INTERNAL, status_details(f"{type(exc).__name__}: {exc}"))

    return wrapper  # type: ignore[return-value]


def status_details(message: str, limit: int = MAX_STATUS_DETAILS_CHARS) -> str:
    """``message`` cut to ``limit`` characters (with a note of how long it was) for a status."""
    if len(message) <= limit:
        return message
    return f"{message[:limit]}... (message cut at {limit} of {len(message)} characters)"


def _already_aborted(context: grpc.ServicerContext) -> bool:
    code = context.code() if hasattr(context, "code") else None
    return code is not None and code != grpc.StatusCode.OK


# --------------------------------------------------------------------------- authentication


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Refuses calls without ``authorization: Bearer <token>`` (constant-time comparison).

    The refusal is built as a handler of the same kind (unary/streaming) as the method it
    replaces, so streaming methods such as reflection are refused cleanly too.
    """

    def __init__(self, token: str, open_method_prefixes: Sequence[str] = OPEN_METHOD_PREFIXES) -> None:
        if not token:
            raise ValueError("token must not be empty")
        self._expected = f"Bearer {token}".encode()
        self._open = tuple(open_method_prefixes)

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        handler = continuation(handler_call_details)
        if handler is None or handler_call_details.method.startswith(self._open):
            return handler
        metadata = dict(handler_call_details.invocation_metadata or ())
        presented = metadata.get("authorization")
        if presented is not None and hmac.compare_digest(str(presented).encode(), self._expected):
            return handler
        reason = "missing 'authorization: Bearer <token>' metadata" if presented is None else "wrong token"
        return _refusal_like(handler, grpc.StatusCode.UNAUTHENTICATED, reason)


def _refusal_like(handler: grpc.RpcMethodHandler, code: grpc.StatusCode, details: str) -> grpc.RpcMethodHandler:
    def refuse(request_or_iterator: Any, context: grpc.ServicerContext) -> Any:
        context.abort(code, details)

    kwargs = {
        "request_deserializer": handler.request_deserializer,
        "response_serializer": handler.response_serializer,
    }
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse, **kwargs)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse, **kwargs)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse, **kwargs)
    return grpc.unary_unary_rpc_method_handler(refuse, **kwargs)


class RequestDecodingInterceptor(grpc.ServerInterceptor):
    """Turns a unary request that does not parse into ``INVALID_ARGUMENT`` naming the message type.

    gRPC's own deserialisation failure is an ``INTERNAL`` "Exception deserializing request!",
    which reads like a server bug. Here the handler receives the raw bytes and parses them
    itself: ``FromString`` errors abort with ``INVALID_ARGUMENT: request to /pkg.Service/Method
    is not a valid serialized pkg.Message (...)``; parsed requests go to the servicer unchanged.
    """

    def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], grpc.RpcMethodHandler | None],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler | None:
        handler = continuation(handler_call_details)
        if (
            handler is None
            or handler.request_streaming
            or handler.response_streaming
            or handler.request_deserializer is None
            or handler.unary_unary is None
        ):
            return handler
        parse, behaviour, method = handler.request_deserializer, handler.unary_unary, handler_call_details.method
        message = getattr(getattr(parse, "__self__", None), "DESCRIPTOR", None)
        type_name = message.full_name if message is not None else "message"

        def decode_then_call(raw: bytes, context: grpc.ServicerContext) -> Any:
            try:
                request = parse(raw)
            except Exception as exc:  # protobuf's DecodeError and friends
                context.abort(
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"request to {method} is not a valid serialized {type_name} ({len(raw)} bytes: {exc})",
                )
            return behaviour(request, context)

        return grpc.unary_unary_rpc_method_handler(
            decode_then_call, request_deserializer=None, response_serializer=handler.response_serializer
        )


# --------------------------------------------------------------------------- the server


@dataclass
class RunningServer:
    """A started server: ``port`` is the bound one (useful with ``port=0``)."""

    server: grpc.Server
    health: health.HealthServicer
    host: str
    port: int
    service_names: tuple[str, ...]
    tls: bool

    @property
    def address(self) -> str:
        """``host:port`` to connect to (IPv6 hosts in brackets)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"

    def stop(self, grace: float | None = 2.0) -> None:
        """Report NOT_SERVING, refuse new calls, let running ones finish within ``grace`` s."""
        self.health.enter_graceful_shutdown()
        self.server.stop(grace).wait()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the server stops; False if ``timeout`` passed first."""
        timed_out = self.server.wait_for_termination(timeout)
        return not timed_out

    def __enter__(self) -> RunningServer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop(grace=None)


def build_server(
    servicers: Sequence[tuple[AddServicerFn, Any]],
    service_names: Sequence[str],
    host: str = "127.0.0.1",
    port: int = 0,
    token: str | None = None,
    tls_cert_path: str | os.PathLike[str] | None = None,
    tls_key_path: str | os.PathLike[str] | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    max_workers: int = 8,
) -> RunningServer:
    """Build, bind and start a server.

    ``servicers`` are ``(add_XServicer_to_server, servicer)`` pairs from the generated
    ``homer_client.v1.*_pb2_grpc`` modules; ``service_names`` their full names
    (``"homer.v1.WholeBodyController"``) for health and reflection. ``port=0`` picks a free
    port. Raises ``ValueError`` for inconsistent settings and ``OSError`` if binding fails.
    """
    if len(servicers) == 0:
        raise ValueError("at least one servicer is needed")
    if not service_names:
        raise ValueError("service_names must name the services for health and reflection")
    if (tls_cert_path is None) != (tls_key_path is None):
        raise ValueError("TLS needs both a certificate (--tls-cert) and a key (--tls-key)")
    if max_message_bytes <= 0:
        raise ValueError(f"max_message_bytes must be positive, got {max_message_bytes}")
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be in 0..65535, got {port}")
    if max_workers < 1:
        raise ValueError(f"max_workers must be >= 1, got {max_workers}")

    interceptors: list[grpc.ServerInterceptor] = [BearerTokenInterceptor(token)] if token else []
    interceptors.append(RequestDecodingInterceptor())
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="homer-grpc"),
        interceptors=interceptors,
        options=[
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.so_reuseport", 0),  # two servers must never share a port by accident
        ],
    )
    for add_fn, servicer in servicers:
        add_fn(servicer, server)

    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection((*service_names, health.SERVICE_NAME, reflection.SERVICE_NAME), server)

    bind = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:
        if tls_cert_path is not None and tls_key_path is not None:
            bound_port = server.add_secure_port(bind, server_credentials(tls_cert_path, tls_key_path))
        else:
            bound_port = server.add_insecure_port(bind)
    except RuntimeError as exc:
        raise OSError(f"cannot bind {bind}: {exc}") from None
    if bound_port == 0:
        raise OSError(f"cannot bind {bind} (port in use or address not available)")

    server.start()
    for name in (*service_names, ""):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return RunningServer(
        server=server,
        health=health_servicer,
        host=host,
        port=bound_port,
        service_names=tuple(service_names),
        tls=tls_cert_path is not None,
    )


# --------------------------------------------------------------------------- serve commands


@dataclass(frozen=True)
class ServerConfig:
    """server"""

    host: str = "127.0.0.1"
    """address to bind; 127.0.0.1 = this machine only"""
    port: int = 0
    """port to bind, 0 = any free one"""
    token: str | None = None
    """bearer token every call but health checks needs (default: $HOMER_TOKEN)"""
    tls_cert: pathlib.Path | None = field(default=None, metadata=option(metavar="PEM"))
    """TLS certificate chain (PEM); needs --tls-key"""
    tls_key: pathlib.Path | None = field(default=None, metadata=option(metavar="PEM"))
    """TLS private key (PEM); needs --tls-cert"""
    max_message_mb: float = field(default=DEFAULT_MAX_MESSAGE_BYTES / 2**20, metadata=option(metavar="MIB"))
    """largest request or response in MiB"""
    max_workers: int = field(default=8, metadata=option(metavar="N"))
    """handler threads"""
    log_level: LogLevel = field(default="INFO", metadata=option(metavar="LEVEL"))
    """least severe level logged: DEBUG, INFO, WARNING, ERROR"""


def start_server(
    servicers: Sequence[tuple[AddServicerFn, Any]], service_names: Sequence[str], config: ServerConfig
) -> RunningServer:
    """``build_server`` with the settings of ``config``; no token in it means ``$HOMER_TOKEN``, if set."""
    return build_server(
        servicers,
        service_names,
        host=config.host,
        port=config.port,
        token=token_or_env(config.token),
        tls_cert_path=config.tls_cert,
        tls_key_path=config.tls_key,
        max_message_bytes=int(config.max_message_mb * 2**20),
        max_workers=config.max_workers,
    )


def configure_logging(level: LogLevel) -> None:
    """Log records of ``level`` and above to stderr, one line each (time, level, logger, message).

    Replaces the plain progress format ``homer``'s entry point set up (``homer.logs.configure_logging``).
    """
    configure_command_logging(level, LOG_FORMAT)


def serve_until_signalled(running: RunningServer, grace_s: float = 2.0) -> int:
    """Print ``serving <services> on HOST:PORT``, then block until SIGINT/SIGTERM and stop.

    The ``serving`` line goes to stdout, not to the log: ``homer.services.launcher`` and the tests
    read the bound port from it (``--port 0``). Must run on the main thread (signal handlers).
    Returns 0 after a clean shutdown.
    """
    stop_requested = threading.Event()
    previous = {}

    def request_stop(signum: int, frame: object) -> None:
        stop_requested.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, request_stop)
    try:
        names = ", ".join(running.service_names)
        print(f"serving {names} on {running.address}{' (TLS)' if running.tls else ''}", flush=True)
        while not stop_requested.wait(timeout=0.5):
            if running.wait(timeout=0):  # stopped from elsewhere
                return 0
        _LOGGER.info("shutting down")
        running.stop(grace_s)
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
