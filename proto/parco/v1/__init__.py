"""``parco.v1``: the service's protocol, version 1, as protobuf messages and gRPC stubs.

``reconstruction.proto`` here is the source; ``reconstruction_pb2`` (messages), its ``.pyi`` and
``reconstruction_pb2_grpc`` (the service's stub and servicer base) are generated from it by
``proto/generate.py`` and committed; this module adds the names of the enums, which the server and
the client both translate. The server is ``parco.service.grpc``, the client
``parco.clients.grpc_client``.
"""

from parco.v1 import reconstruction_pb2 as _pb

MESH_FORMATS = {"glb": _pb.MESH_FORMAT_GLB, "ply": _pb.MESH_FORMAT_PLY, "obj": _pb.MESH_FORMAT_OBJ}
"""Mesh format name (as HTTP's ``format`` query parameter) -> ``MeshFormat``."""
MESH_METHODS = {"sparse": _pb.MESH_METHOD_SPARSE, "dense": _pb.MESH_METHOD_DENSE}
"""Meshing method name (as HTTP's ``method``) -> ``MeshMethod``."""
REFINEMENTS = {
    "off": _pb.REFINEMENT_OFF,
    "applied": _pb.REFINEMENT_APPLIED,
    "reverted": _pb.REFINEMENT_REVERTED,
    "shortened": _pb.REFINEMENT_SHORTENED,
}
"""Test-time refinement outcome (as HTTP's ``Parco-Refinement`` header) -> ``Refinement``."""

__all__ = ["MESH_FORMATS", "MESH_METHODS", "REFINEMENTS"]
