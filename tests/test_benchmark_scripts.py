"""The step benchmarks run (tiny shapes): a preset that breaks is caught here, not on a GPU day."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_controller_step_suite_dmc_preset_reports_its_json():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "controller_step.py"), "--preset", "suite-dmc",
         "--batch", "2", "--burn-in", "2", "--horizon", "2", "--steps", "1", "--threads", "1"],
        capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["preset"] == "suite-dmc" and result["horizon"] == 2 and result["frames_per_segment"] == 3
    assert result["fp32_s_per_step"] > 0 and result["flops_per_step"] > 0 and result["sync_ops_per_step"] == 0
