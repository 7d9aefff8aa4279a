"""The serving path, the geometry and the data engine must run where torch is not installed."""

from tests.support import run_without_torch

TORCH_FREE = [
    "model",
    "model.cli",
    "model.geometry.frames",
    "model.geometry.tube",
    "model.geometry.sampling",
    "model.geometry.mesh",
    "model.geometry.meshing",
    "model.geometry.topology",
    "model.geometry.metrics",
    "model.data.gripper",
    "model.data.camera",
    "model.data.band",
    "model.data.observe",
    "model.data.dataset",
    "model.data.windows",
    "model.data.scenes",
    "model.scoring",
    "model.served_eval",
    "export",
    "export.cli",
    "export.manifest",
    "service",
    "service.engine",
    "service.engine.engine",
    "service.engine.refine",
    "bench.run",
    "bench.compare_bundles",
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
