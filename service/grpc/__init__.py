"""The gRPC front-end: ``parco.v1.ReconstructionService`` (``proto/parco/v1/reconstruction.proto``) over
the same engine, session store, worker pool and limits as the HTTP API, plus the standard health and
reflection services. ``GrpcFrontEnd`` is the server, ``ReconstructionServicer`` the calls, ``errors``
the mapping from HTTP problems to gRPC statuses and ``convert`` the messages."""

from parco.service.grpc.server import GrpcFrontEnd
from parco.service.grpc.servicer import SERVICE_NAME, ReconstructionServicer

__all__ = ["SERVICE_NAME", "GrpcFrontEnd", "ReconstructionServicer"]
