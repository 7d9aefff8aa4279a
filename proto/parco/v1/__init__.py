"""``parco.v1``: the service's protocol, version 1, as protobuf messages and gRPC stubs.

``reconstruction.proto`` here is the source; ``reconstruction_pb2`` (messages), its ``.pyi`` and
``reconstruction_pb2_grpc`` (the service's stub and servicer base) are generated from it by
``proto/generate.py`` and committed. The server is ``parco.service.grpc``, the client
``parco.clients.grpc_client``.
"""
