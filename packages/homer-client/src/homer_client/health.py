"""The standard gRPC health check (``grpc.health.v1.Health/Check``) spoken with grpcio alone.

Its two tiny messages are encoded here by hand: no grpcio-health-checking on the robot, and no
second registration of ``grpc/health/v1/health.proto`` in a server that imports ``grpc_health``.
``wait_for_health`` blocks until a server reports SERVING.
"""

from __future__ import annotations

import enum
import time

import grpc

CHECK_METHOD = "/grpc.health.v1.Health/Check"

# Protobuf wire types (https://protobuf.dev/programming-guides/encoding/).
_VARINT, _FIXED64, _LENGTH_DELIMITED, _FIXED32 = 0, 1, 2, 5


class ServingStatus(enum.IntEnum):
    """``grpc.health.v1.HealthCheckResponse.ServingStatus``."""

    UNKNOWN = 0
    SERVING = 1
    NOT_SERVING = 2
    SERVICE_UNKNOWN = 3  # only sent by the Watch method


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low, value = value & 0x7F, value >> 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


def _decode_varint(data: bytes, offset: int) -> tuple[int, int]:
    """``(value, offset after it)`` of the varint at ``offset``; ``ValueError`` if truncated or longer than 10 bytes."""
    value = 0
    for shift in range(0, 70, 7):
        if offset >= len(data):
            raise ValueError("health reply: truncated varint")
        byte = data[offset]
        offset += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, offset
    raise ValueError("health reply: varint longer than 10 bytes")


def encode_request(service: str = "") -> bytes:
    """A serialised ``HealthCheckRequest`` asking about ``service`` (``""``: the server as a whole)."""
    if not service:
        return b""  # proto3 leaves a default (empty) field out
    name = service.encode("utf-8")
    return bytes([1 << 3 | _LENGTH_DELIMITED]) + _encode_varint(len(name)) + name


def decode_response(data: bytes) -> int:
    """The ``status`` of a serialised ``HealthCheckResponse`` (0, UNKNOWN, when absent).

    Unknown fields are skipped and a repeated field's last value wins, as protobuf parsers do;
    an enum value this module does not name is returned as the plain int.
    """
    status = 0
    offset = 0
    while offset < len(data):
        key, offset = _decode_varint(data, offset)
        field, wire_type = key >> 3, key & 0x7
        if wire_type == _VARINT:
            value, offset = _decode_varint(data, offset)
            if field == 1:
                status = value - (1 << 64) if value >= 1 << 63 else value  # int32 enums travel sign-extended
        elif wire_type == _FIXED64:
            offset += 8
        elif wire_type == _FIXED32:
            offset += 4
        elif wire_type == _LENGTH_DELIMITED:
            length, offset = _decode_varint(data, offset)
            offset += length
        else:
            raise ValueError(f"health reply: unsupported wire type {wire_type} (field {field})")
        if offset > len(data):
            raise ValueError(f"health reply: field {field} runs past the end of the message")
    return status


def status_name(status: int) -> str:
    """``"SERVING"`` for 1, and so on; ``"status 7"`` for a value the enum does not name."""
    try:
        return ServingStatus(status).name
    except ValueError:
        return f"status {status}"


def check(channel: grpc.Channel, service: str = "", timeout_s: float = 2.0, wait_for_ready: bool = False) -> int:
    """One ``Health/Check`` call: the status the server reports for ``service`` (``grpc.RpcError`` on failure)."""
    rpc = channel.unary_unary(CHECK_METHOD, request_serializer=encode_request, response_deserializer=decode_response)
    return rpc(service, timeout=timeout_s, wait_for_ready=wait_for_ready)


def wait_for_health(channel: grpc.Channel, service: str = "", timeout_s: float = 10.0) -> None:
    """Block until ``grpc.health.v1.Health/Check(service)`` answers SERVING.

    ``service=""`` asks about the server as a whole. Retries while the server is unreachable
    or not yet serving; raises ``TimeoutError`` (with the last status seen) after
    ``timeout_s``, and re-raises at once an error that waiting cannot fix (for example
    ``NOT_FOUND`` for a service the server does not have).
    """
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    delay_s = 0.02
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"health of service {service!r} not SERVING after {timeout_s:g} s (last: {last})")
        try:
            status = check(channel, service, timeout_s=min(remaining, 2.0), wait_for_ready=True)
        except grpc.RpcError as exc:
            code = exc.code()  # type: ignore[attr-defined]
            if code not in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED):
                raise
            last = f"{code.name}: {exc.details()}"  # type: ignore[attr-defined]
        else:
            if status == ServingStatus.SERVING:
                return
            last = status_name(status)
        time.sleep(min(delay_s, max(deadline - time.monotonic(), 0.0)))
        delay_s = min(delay_s * 2, 0.5)
