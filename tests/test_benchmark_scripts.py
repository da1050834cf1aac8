"""The step benchmarks run (tiny shapes): a preset that breaks is caught here, not on a GPU day."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _last_json(args: list[str]) -> dict:
    """Run a benchmark script (args after the interpreter) and read its last-line JSON."""
    out = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_controller_step_suite_dmc_preset_reports_its_json():
    result = _last_json([str(ROOT / "benchmarks" / "controller_step.py"), "--preset", "suite-dmc",
                         "--batch", "2", "--burn-in", "2", "--horizon", "2", "--steps", "1", "--threads", "1"])
    assert result["preset"] == "suite-dmc" and result["horizon"] == 2 and result["frames_per_segment"] == 3
    assert result["fp32_s_per_step"] > 0 and result["flops_per_step"] > 0 and result["sync_ops_per_step"] == 0


def test_step_benchmarks_time_fp32_alone_for_a_cpu_that_emulates_bf16():
    """``--precision fp32``: bf16 is not timed (a paper-size bf16 step takes many minutes on
    an AVX2-only CPU) and reads ``null``; fp32 and the counts are still reported."""
    wm = _last_json([str(ROOT / "benchmarks" / "wm_step.py"), "--benchmark", "dmc", "--batch", "1", "--steps", "1",
                     "--threads", "1", "--precision", "fp32"])
    assert wm["fp32_s_per_step"] > 0 and wm["mfu_fp32"] > 0 and wm["aten_ops_per_step"] > 0
    assert wm["bf16_s_per_step"] is None and wm["mfu_bf16"] is None
    tok = _last_json([str(ROOT / "benchmarks" / "tokenizer_step.py"), "--batch", "2", "--steps", "1", "--threads", "1",
                      "--skip-perceptual", "--precision", "fp32"])
    assert tok["fp32_s_per_step"] > 0 and tok["mfu_fp32"] > 0
    assert tok["bf16_s_per_step"] is None and tok["mfu_bf16"] is None and tok["fp32_perceptual_s_per_step"] is None


def test_reward_probe_reads_a_runs_checkpoint_and_replay(fit_tiny, tiny_config, tmp_path):
    """benchmarks/reward_probe.py on a tiny CartPole run (2 epochs of 40 steps): every stored
    step is rewarded (CartPole pays 1 a step), so the 'other' group is empty and reads null."""
    fit_tiny("--trainer.callbacks", "[]", "--trainer.logger", "false")
    result = _last_json([str(ROOT / "benchmarks" / "reward_probe.py"), "--config", tiny_config,
                         "--checkpoint", str(tmp_path / "run" / "checkpoints" / "last.ckpt"), "--segment", "4"])
    assert result["steps"] == 80 and result["rewarded_steps"] == 80 and result["terminal_steps"] >= 1
    assert result["rewarded"]["count"] == 80 and result["rewarded"]["reward_true_mean"] == 1.0
    assert result["terminal"]["count"] == result["terminal_steps"]
    assert 0.0 <= result["terminal"]["p_terminal_min"] <= result["terminal"]["p_terminal_max"] <= 1.0
    assert result["other"]["count"] == 0 and result["other"]["reward_pred_mean"] is None
