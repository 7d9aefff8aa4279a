"""``parco`` reports bad input in one line (exit status 1 with the message), not a traceback."""

import numpy as np
import pytest

from parco.cli import main


def test_unknown_config_key_is_a_one_line_error(tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--preset", "cpu", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
              "--set", "train.stpes=3"])  # fmt: skip
    msg = str(exc.value)
    assert msg.startswith("parco train: error: unknown config key 'train.stpes'")
    assert "did you mean 'steps'" in msg
    assert not (tmp_path / "run").exists()


def test_missing_dataset_is_a_one_line_error(tmp_path):
    with pytest.raises(SystemExit, match=r"parco evaluate: error: .*parco data generate"):
        main(["evaluate", "--checkpoint", str(tmp_path / "x.pt"), "--data", str(tmp_path / "none"),
              "--out", str(tmp_path / "eval")])  # fmt: skip


def test_data_generate_names_its_minimum_sequences(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["data", "generate", "--sequences", "1", "--out", str(tmp_path / "d")])
    assert exc.value.code == 2 and "--sequences: must be at least 2, got 1" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
    with pytest.raises(SystemExit):
        main(["data", "generate", "--help"])
    assert "at least 2" in capsys.readouterr().out


def test_parco_serve_imports_nothing_from_training_export_or_bench():
    from tests.support import run_without_torch

    out = run_without_torch("""
        from parco.cli import build_parser
        build_parser(["serve", "--help"])
        bad = sorted(m for m in sys.modules if m.startswith(("parco.model", "parco.export", "parco.bench")))
        print(bad)
    """)
    assert out.stdout.strip() == "[]"


def test_data_recording_writes_what_the_client_streams(tiny_data, tmp_path, capsys):
    from parco.core.recording import read_recording
    from parco.model.data.dataset import BandDataset

    out = tmp_path / "rec.npz"
    main(["data", "recording", "--data", str(tiny_data), "--start", "2", "--stop", "7", "--out", str(out)])
    assert "5 depth-camera frames" in capsys.readouterr().out
    idx, clouds, center, n = read_recording(out)
    seq = BandDataset(tiny_data).sequences[-1]
    assert idx == [2, 3, 4, 5, 6] and n == 5 and center is None
    for f, cloud in zip(idx, clouds, strict=True):
        np.testing.assert_array_equal(cloud, seq.camera_points(f))
    with pytest.raises(ValueError, match=r"is a folder, not a recording.*parco data recording"):
        read_recording(tiny_data)
