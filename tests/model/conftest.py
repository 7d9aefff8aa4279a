"""Fixtures shared by the training tests."""

import pytest

from parco.model.data.dataset import GenerateConfig, generate


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """A two-sequence, 16-frame dataset (seed 3): small enough to train a few steps on."""
    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(
        out,
        GenerateConfig(sequences=2, frames=16, seed=3, surface_points=512, workers=1, chunk=8),
        progress=False,
    )
    return out
