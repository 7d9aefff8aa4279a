"""Defaults of the whole suite: apps built by the tests serve HTTP only unless a test asks for gRPC
(``Settings(grpc=True, grpc_port=0)``), so no test binds the fixed gRPC port 50051."""

import os

os.environ.setdefault("PARCO_GRPC", "false")
