"""ParCo-SDF: partial-to-complete signed distance fields of a deformable rubber band, trained and served.

One import namespace over the repository's folders (see the README's architecture section):

- ``parco.core``: the torch-free frame contract, geometry, meshing, topology, metrics and bundle format;
- ``parco.model``: the data engine, the networks, training and evaluation (torch);
- ``parco.export``: checkpoints -> ONNX bundles;
- ``parco.service``: the torch-free inference engine and the HTTP and gRPC service;
- ``parco.clients``: the thin Python clients (HTTP and gRPC);
- ``parco.v1``: the gRPC protocol's generated messages and stubs;
- ``parco.bench``: benchmarks and the served-path evaluation;
- ``parco.cli``: the ``parco`` command line.

Importing this package imports nothing else.
"""

import importlib.metadata

try:
    __version__ = importlib.metadata.version("parco-sdf")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a checkout that was never installed
    __version__ = "0.0.0+unknown"
"""The installed distribution's version (``pyproject.toml``); what the service and the client report."""
