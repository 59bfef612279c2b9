"""Waiting on the standard gRPC health service."""

from __future__ import annotations

import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def wait_serving(channel: grpc.Channel, service: str, timeout_s: float) -> None:
    """Poll grpc.health.v1 until `service` is SERVING; TimeoutError after `timeout_s`."""
    stub = health_pb2_grpc.HealthStub(channel)
    until = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < until:
        try:
            status = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=1.0)
            if status.status == health_pb2.HealthCheckResponse.SERVING:
                return
            last = health_pb2.HealthCheckResponse.ServingStatus.Name(status.status)
        except grpc.RpcError as e:
            last = f"{e.code().name}: {e.details()}"
        time.sleep(0.05)
    raise TimeoutError(f"{service} not SERVING after {timeout_s} s ({last})")
