"""Defaults of the whole suite: apps built by the tests serve HTTP only unless a test asks for gRPC
(``Settings(grpc=True, grpc_port=0)``), so no test binds the fixed gRPC port 50051."""

import os

import pytest

os.environ.setdefault("PARCO_GRPC", "false")


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """A two-sequence, 16-frame dataset (seed 3): small enough to train a few steps on."""
    from parco.model.data.dataset import GenerateConfig, generate

    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(
        out,
        GenerateConfig(sequences=2, frames=16, seed=3, surface_points=512, workers=1, chunk=8),
        progress=False,
    )
    return out
