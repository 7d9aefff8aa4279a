"""The serving path, the geometry and the data engine must run where torch is not installed."""

from tests.support import run_without_torch

TORCH_FREE = [
    "parco.model",
    "parco.cli",
    "parco.core.frames",
    "parco.core.tube",
    "parco.core.sampling",
    "parco.core.mesh",
    "parco.core.meshing",
    "parco.core.topology",
    "parco.core.metrics",
    "parco.model.data.gripper",
    "parco.model.data.camera",
    "parco.model.data.band",
    "parco.model.data.observe",
    "parco.model.data.dataset",
    "parco.model.data.windows",
    "parco.model.data.scenes",
    "parco.model.scoring",
    "parco.bench.served_eval",
    "parco.export",
    "parco.export.cli",
    "parco.core.manifest",
    "parco.service",
    "parco.service.engine",
    "parco.service.engine.engine",
    "parco.service.engine.stream",
    "parco.service.engine.cancel",
    "parco.service.engine.refine",
    "parco.bench.run",
    "parco.bench.compare_bundles",
]


def test_modules_import_with_torch_blocked():
    out = run_without_torch(f"""
        import importlib
        for name in {TORCH_FREE!r}:
            importlib.import_module(name)
        assert "torch" not in sys.modules
        print("ok")
    """)
    assert out.stdout.strip() == "ok"
