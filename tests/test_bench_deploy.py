"""The deployment benchmarks run: the control loop's JSON, and the GPU check's quick exit where there is no CUDA."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def run_bench(script: str, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "bench" / script), *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_control_loop_reports_misses_and_jitter(tmp_path):
    out = tmp_path / "loop.json"
    done = run_bench("control_loop.py", "--rates", "100", "--seconds", "0.5", "--fixed-alpha", "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    (loop,) = report["loops"]
    assert loop["rate_hz"] == 100 and loop["steps"] == 50 and loop["fixed_alpha"]
    assert 0 <= loop["deadline_misses"] <= loop["steps"]
    assert set(loop["jitter_us"]) == set(loop["act_us"]) == {"p50", "p99", "max"}
    assert loop["model"] == "random weights, dims 43 / 7"  # 100 Hz is not the lander's 50: the robot's dims


@pytest.mark.skipif(torch.cuda.is_available(), reason="the no-CUDA path: on a GPU machine the check runs for minutes")
def test_gpu_check_exits_quickly_without_cuda(tmp_path):
    out = tmp_path / "gpu.json"
    done = run_bench("gpu_check.py", "--out", str(out), timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["cuda"] is False and "reason" in report and "parts" not in report
    assert report["total_seconds"] < 30
    assert json.loads(done.stdout) == report


def test_latency_times_the_error_memory_rule(tmp_path):
    """bench/latency.py with a rule that remembers: each timed batch size starts new episodes (`Copilot.reset`), so the
    memory sized for one batch is not handed another's rows (it raised before), and the JSON records the rule it timed."""
    out = tmp_path / "latency.json"
    done = run_bench("latency.py", "--budget", "0.05", "--rounds", "1", "--repeats", "50", "--warmup", "1", "--batch-sizes", "1", "4",
                     "--no-onnx", "--no-diagnostics", "--adaptive_rule", "error_memory=0.5", "--out", str(out))
    assert done.returncode == 0, done.stderr[-2000:]
    copilots = json.loads(out.read_text())["copilots"]
    for name in ("csa-adaptive", "csa-dagger-adaptive"):
        assert copilots[name]["rule"]["error_memory"] == 0.5
        for impl in copilots[name]["implementations"].values():
            assert {"batch_1", "batch_4"} <= set(impl) and all(impl[b]["p50_ms"] > 0 for b in ("batch_1", "batch_4"))
