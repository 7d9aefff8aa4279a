"""The serving path, the geometry and the data engine must run where torch is not installed."""

import subprocess
import sys
import textwrap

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
    "export",
    "export.cli",
    "export.manifest",
    "service",
    "service.engine",
    "service.engine.engine",
    "bench.run",
]


def test_modules_import_with_torch_blocked():
    code = textwrap.dedent(f"""
        import importlib, sys

        class Block:
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch."):
                    raise ImportError("torch is blocked in this test")
                return None

        sys.meta_path.insert(0, Block())
        for name in {TORCH_FREE!r}:
            importlib.import_module(name)
        assert "torch" not in sys.modules
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
