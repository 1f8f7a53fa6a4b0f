"""benchmarks/device_check.py runs on the CPU too, so the GPU check cannot rot."""

import json

import pytest
import torch

from conftest import load_benchmark


@pytest.mark.slow
def test_the_quick_check_passes_on_the_cpu(tmp_path):
    out = tmp_path / "check.json"
    report = load_benchmark("device_check").main(["--device", "cpu", "--quick", "--out", str(out)])
    assert report["ok"], {k: v for k, v in report.items() if isinstance(v, dict) and not v["ok"]}
    assert json.loads(out.read_text()) == report
    assert report["cat_protocol"]["largest_gap"] == 0  # the same device twice: bit for bit
    assert report["repeatability"]["same_policy"]
    assert report["training_loop"]["frames"] == 320 and report["training_loop"]["frames_per_s"] > 0
    assert set(report["env"]) == {"ok", "N=16", "N=64"}


def test_a_missing_gpu_is_refused_in_one_line(capsys):
    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    with pytest.raises(SystemExit):
        load_benchmark("device_check").main(["--device", "cuda"])
    assert "no GPU is available" in capsys.readouterr().err
