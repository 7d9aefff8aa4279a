"""``parco`` reports bad input in one line (exit status 1 with the message), not a traceback."""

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
