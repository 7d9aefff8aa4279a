"""``GrpcFrontEnd``: the gRPC server (``grpc.aio``) of one ``Service``, on the same event loop as the
HTTP app, so both front-ends share one engine, one session store (and its asyncio locks), one worker pool
and one set of limits. ``create_app`` starts it in its lifespan when ``settings.grpc`` is on.

Besides ``parco.v1.ReconstructionService`` it serves the standard ``grpc.health.v1.Health`` (NOT_SERVING
until the model is loaded, then SERVING, NOT_SERVING again while shutting down) and server reflection
(``grpcurl``, ``grpc_cli`` and other generic tools list and call the methods), neither behind API keys.

Limits: messages in are at most ``max_body_bytes`` (RESOURCE_EXHAUSTED past it, from gRPC itself,
before the message is parsed), messages out at most ``grpc_max_send_bytes``; at most
``grpc_max_concurrent_rpcs`` calls at once (streams included; more are refused RESOURCE_EXHAUSTED), on
top of the admission and per-session limits every call's work passes like an HTTP request's. Keepalive
pings are answered, and a connection idle for ``grpc_max_connection_idle_s`` is closed.
"""

from __future__ import annotations

import logging

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from parco.service.grpc.servicer import SERVICE_NAME, ReconstructionServicer
from parco.service.state import Service
from parco.v1 import reconstruction_pb2_grpc as pb_grpc

log = logging.getLogger("parco.service.grpc")
HEALTH_NAME = health_pb2.DESCRIPTOR.services_by_name["Health"].full_name


class GrpcFrontEnd:
    """The gRPC server of ``service``: ``start`` (binds ``settings.host:grpc_port``), ``mark_ready``
    once the engine is loaded, ``stop``."""

    def __init__(self, service: Service):
        self.service = service
        self.servicer = ReconstructionServicer(service)
        self.health = health.aio.HealthServicer()
        self.server: grpc.aio.Server | None = None
        """The server, made by ``start`` on the running event loop (grpc.aio binds to the loop)."""
        self.port: int | None = None
        """The bound port once started (``grpc_port`` 0 picks a free one)."""

    async def start(self) -> int:
        """Bind ``settings.host:grpc_port`` and serve (health NOT_SERVING until ``mark_ready``)."""
        s = self.service.settings
        server = grpc.aio.server(
            options=[
                ("grpc.max_receive_message_length", s.max_body_bytes),
                ("grpc.max_send_message_length", s.grpc_max_send_bytes),
                ("grpc.max_connection_idle_ms", int(s.grpc_max_connection_idle_s * 1000)),
                ("grpc.http2.max_pings_without_data", 0),
                ("grpc.keepalive_permit_without_calls", 1),
                ("grpc.so_reuseport", 0),
            ],
            maximum_concurrent_rpcs=s.grpc_max_concurrent_rpcs,
        )
        pb_grpc.add_ReconstructionServiceServicer_to_server(self.servicer, server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, server)
        reflection.enable_server_reflection((SERVICE_NAME, HEALTH_NAME, reflection.SERVICE_NAME), server)
        address = f"[{s.host}]:{s.grpc_port}" if ":" in s.host else f"{s.host}:{s.grpc_port}"
        self.port = server.add_insecure_port(address)
        await self._set(health_pb2.HealthCheckResponse.NOT_SERVING)
        await server.start()
        self.server = server
        log.info("gRPC on %s:%d", s.host, self.port)
        return self.port

    async def _set(self, status: int) -> None:
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    async def mark_ready(self) -> None:
        """SERVING: the model is loaded."""
        await self._set(health_pb2.HealthCheckResponse.SERVING)

    async def stop(self, grace_s: float) -> None:
        """NOT_SERVING, then stop taking calls; calls in progress get ``grace_s`` seconds to end."""
        await self.health.enter_graceful_shutdown()
        if self.server is not None:
            await self.server.stop(grace_s)


__all__ = ["HEALTH_NAME", "GrpcFrontEnd"]
