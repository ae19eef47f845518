"""Client channels to HoMeR servers and the one call policy of every HoMeR client (grpcio only).

``open_channel``: the servers' message limit (64 MiB), optional TLS, an optional bearer token on
every call, and a short reconnect back-off (0.1 s growing to 1 s; gRPC's own grows to 120 s), so a
restarted server is found again within about a second. ``call_with_retry``: a deadline per attempt,
``UNAVAILABLE`` retried until ``retry_deadline_s``, every failure a :class:`ServiceError` naming the
service. ``CallStats`` counts calls and their round-trip time per method.
"""

from __future__ import annotations

import ipaddress
import os
import pathlib
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, TypeVar

import grpc

from homer_client.health import wait_for_health as wait_for_health  # re-exported: part of the channel API

TOKEN_ENV = "HOMER_TOKEN"
"""The environment variable every HoMeR client and server reads its bearer token from."""


def token_or_env(token: str | None) -> str | None:
    """``token`` if given, else ``$HOMER_TOKEN`` if set and not empty, else None (no token)."""
    return token or os.environ.get(TOKEN_ENV) or None


DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
# Channel arguments: first reconnect attempt 0.1 s after a connection failure, then back-off
# growing to at most 1 s between attempts (gRPC's defaults: 1 s growing to 120 s).
RECONNECT_OPTIONS: tuple[tuple[str, int], ...] = (
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 1000),
)
Reply = TypeVar("Reply")
_Client = TypeVar("_Client", bound="ServiceClient")


class _CallDetails(NamedTuple):
    """``grpc.ClientCallDetails`` with replaced metadata (the grpc type is abstract)."""

    method: str
    timeout: float | None
    metadata: Any
    credentials: grpc.CallCredentials | None
    wait_for_ready: bool | None
    compression: grpc.Compression | None


class _BearerToken(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds ``authorization: Bearer <token>`` to the metadata of every call."""

    def __init__(self, token: str) -> None:
        self._header = ("authorization", f"Bearer {token}")

    def _with_token(self, details: grpc.ClientCallDetails) -> _CallDetails:
        metadata = [m for m in (details.metadata or ()) if m[0] != "authorization"]
        metadata.append(self._header)
        return _CallDetails(
            details.method,
            details.timeout,
            metadata,
            details.credentials,
            getattr(details, "wait_for_ready", None),
            getattr(details, "compression", None),
        )

    def intercept_unary_unary(self, continuation: Callable, details: grpc.ClientCallDetails, request: Any) -> Any:
        return continuation(self._with_token(details), request)

    def intercept_unary_stream(self, continuation: Callable, details: grpc.ClientCallDetails, request: Any) -> Any:
        return continuation(self._with_token(details), request)

    def intercept_stream_unary(self, continuation: Callable, details: grpc.ClientCallDetails, requests: Any) -> Any:
        return continuation(self._with_token(details), requests)

    def intercept_stream_stream(self, continuation: Callable, details: grpc.ClientCallDetails, requests: Any) -> Any:
        return continuation(self._with_token(details), requests)


# Reply fields in which the HoMeR services report their own compute time of a call, ms.
SERVER_TIME_FIELDS: tuple[str, ...] = ("solve_time_ms", "inference_time_ms")


class CallStats(grpc.UnaryUnaryClientInterceptor):
    """Per full method name (``/homer.v1.WholeBodyController/Solve``): calls, their round-trip
    seconds, and the server's reported compute seconds (thread-safe).

    Each attempt of a retried call counts once. The round trip is measured from the call to
    its completion (recorded by a done-callback, so a call sent with ``.future()`` is counted
    without being waited for), so it includes serialisation, the transport and the server's
    work; the server's compute is read from the reply's ``solve_time_ms`` /
    ``inference_time_ms`` when it has one (``SERVER_TIME_FIELDS``), so ``round trip - compute``
    is what the transport costs.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.seconds: dict[str, float] = {}
        self.server_seconds: dict[str, float] = {}

    def intercept_unary_unary(self, continuation: Callable, details: grpc.ClientCallDetails, request: Any) -> Any:
        started = time.perf_counter()
        method = details.method

        def record(outcome: grpc.Future) -> None:
            elapsed_s = time.perf_counter() - started
            server_s = 0.0
            if not outcome.cancelled() and outcome.exception() is None:
                reply = outcome.result()
                for name in SERVER_TIME_FIELDS:
                    if name in type(reply).DESCRIPTOR.fields_by_name:
                        server_s = getattr(reply, name) / 1e3
            with self._lock:
                self.counts[method] = self.counts.get(method, 0) + 1
                self.seconds[method] = self.seconds.get(method, 0.0) + elapsed_s
                self.server_seconds[method] = self.server_seconds.get(method, 0.0) + server_s

        outcome = continuation(details, request)
        outcome.add_done_callback(record)  # runs at once for a finished (blocking) call
        return outcome

    def count(self, method_suffix: str = "") -> int:
        """Calls of the methods whose name ends with ``method_suffix`` (for example ``"/Solve"``)."""
        with self._lock:
            return sum(n for method, n in self.counts.items() if method.endswith(method_suffix))

    def total_seconds(self, method_suffix: str = "") -> float:
        """Round-trip seconds of those calls."""
        with self._lock:
            return sum(s for method, s in self.seconds.items() if method.endswith(method_suffix))

    def server_total_seconds(self, method_suffix: str = "") -> float:
        """Compute seconds the server reported for those calls."""
        with self._lock:
            return sum(s for method, s in self.server_seconds.items() if method.endswith(method_suffix))

    def reset(self) -> None:
        with self._lock:
            self.counts.clear()
            self.seconds.clear()
            self.server_seconds.clear()


def is_loopback(address: str) -> bool:
    """Whether ``host:port`` names this machine (``localhost``, ``127.x.y.z``, ``[::1]``)."""
    host = address.rsplit(":", 1)[0].strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def open_channel(
    address: str,
    token: str | None = None,
    tls_ca_path: str | os.PathLike[str] | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    interceptors: Sequence[grpc.UnaryUnaryClientInterceptor] = (),
) -> grpc.Channel:
    """A channel to ``address`` (``host:port``).

    ``tls_ca_path``: PEM root certificate(s) to verify the server with (turns TLS on); the
    server's certificate must name the host in ``address``. ``token``: sent on every call.
    ``interceptors`` (for example a :class:`CallStats`) see every call, outermost first.
    The caller closes the channel (``channel.close()`` or ``with``).
    """
    if not address or ":" not in address:
        raise ValueError(f"address must be 'host:port', got {address!r}")
    if max_message_bytes <= 0:
        raise ValueError(f"max_message_bytes must be positive, got {max_message_bytes}")
    options = [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        *RECONNECT_OPTIONS,
    ]
    if tls_ca_path is not None:
        credentials = grpc.ssl_channel_credentials(root_certificates=pathlib.Path(tls_ca_path).read_bytes())
        channel = grpc.secure_channel(address, credentials, options=options)
    else:
        channel = grpc.insecure_channel(address, options=options)
    if token:
        channel = grpc.intercept_channel(channel, _BearerToken(token))
    if interceptors:
        channel = grpc.intercept_channel(channel, *interceptors)
    return channel


class ServiceError(grpc.RpcError):
    """A call to a HoMeR service that failed (after retrying, for ``UNAVAILABLE``).

    ``code()`` and ``details()`` are gRPC's, as on any ``grpc.RpcError``; ``str()`` says which
    service at which address, which method, the status, and for an unreachable server how long
    the client kept trying.
    """

    def __init__(
        self,
        service: str,
        address: str,
        method: str,
        code: grpc.StatusCode,
        details: str,
        attempts: int = 1,
        waited_s: float = 0.0,
    ) -> None:
        self.service = service
        self.address = address
        self.method = method
        self.attempts = attempts
        self.waited_s = waited_s
        self._code = code
        self._details = details
        if code == grpc.StatusCode.UNAVAILABLE:
            message = (
                f"{service} service at {address} is unavailable: {method} failed {attempts} time(s) over "
                f"{waited_s:.1f} s (UNAVAILABLE: {details})"
            )
        else:
            message = f"{service} service at {address}: {method} failed with {code.name}: {details}"
        super().__init__(message)

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def call_with_retry(
    rpc: Callable[..., Reply],
    request: object,
    service: str,
    address: str,
    method: str,
    timeout_s: float,
    retry_deadline_s: float,
) -> Reply:
    """``rpc(request, timeout=timeout_s)``, retrying ``UNAVAILABLE`` until ``retry_deadline_s``.

    Returns within ``retry_deadline_s + timeout_s``; any failure raises :class:`ServiceError`
    naming ``service`` (``"WBC"``), ``address`` and ``method`` (``"Solve"``).
    """
    started = time.monotonic()
    give_up_at = started + retry_deadline_s
    delay_s = 0.05
    attempts = 0
    while True:
        attempts += 1
        try:
            return rpc(request, timeout=timeout_s)
        except grpc.RpcError as exc:
            code = exc.code()  # type: ignore[attr-defined]
            remaining_s = give_up_at - time.monotonic()
            if code != grpc.StatusCode.UNAVAILABLE or remaining_s <= 0:
                details = exc.details() or ""  # type: ignore[attr-defined]
                raise ServiceError(
                    service, address, method, code, details, attempts, time.monotonic() - started
                ) from None
            time.sleep(min(delay_s, remaining_s))
            delay_s = min(delay_s * 2, 1.0)


class ServiceClient:
    """One connection to a HoMeR server: a channel with the token and TLS, deadlines on every call,
    retries of ``UNAVAILABLE`` within ``retry_deadline_s`` (:func:`call_with_retry`), errors that
    name the service. Close it (or use ``with``) when done; the clients of the three services
    subclass it and set ``service`` (the name in error messages), ``stub_class`` (their generated
    stub, built on the channel as ``self._stub``) and ``default_timeout_s`` (the per-call deadline
    when ``timeout_s`` is not given).
    """

    service = "HoMeR"
    stub_class: Callable[[grpc.Channel], Any] | None = None
    default_timeout_s = 10.0

    def __init__(
        self,
        address: str,
        token: str | None = None,
        timeout_s: float | None = None,
        retry_deadline_s: float = 10.0,
        tls_ca_path: str | os.PathLike[str] | None = None,
        interceptors: Sequence[grpc.UnaryUnaryClientInterceptor] = (),
    ) -> None:
        if timeout_s is None:
            timeout_s = self.default_timeout_s
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if retry_deadline_s < 0:
            raise ValueError(f"retry_deadline_s must be >= 0, got {retry_deadline_s}")
        self.address = address
        self.timeout_s = float(timeout_s)
        self.retry_deadline_s = float(retry_deadline_s)
        self._channel = open_channel(address, token=token, tls_ca_path=tls_ca_path, interceptors=interceptors)
        self._stub = self.stub_class(self._channel) if self.stub_class is not None else None
        self._closed = False

    def _call(self, rpc: Callable[..., Reply], request: object, method: str) -> Reply:
        if self._closed:
            raise RuntimeError(f"{type(self).__name__}({self.address!r}) is closed")
        return call_with_retry(rpc, request, self.service, self.address, method, self.timeout_s, self.retry_deadline_s)

    def close(self) -> None:
        """Close the channel (idempotent); later calls raise ``RuntimeError``."""
        if not self._closed:
            self._closed = True
            self._channel.close()

    def __enter__(self: _Client) -> _Client:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
