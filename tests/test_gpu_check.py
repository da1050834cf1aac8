"""scripts/gpu_check.sh without a GPU (issue 46): the dry run (tiny shapes on the CPU) runs every
stage and writes the JSON the GPU run writes; without CUDA the real run measures nothing; the
wheel list covers what the GPU image lacks; the device-marked tests exist."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_check.sh"


def _names(path: Path, left_out: bool = False) -> set[str]:
    """Normalised distribution names of a package list (first word of each line; with
    ``left_out`` the ``# left-out: NAME`` notes instead)."""
    names = set()
    for line in path.read_text().splitlines():
        if left_out:
            if "left-out:" in line:
                names.add(_norm(line.split("left-out:", 1)[1].split()[0]))
            continue
        word = line.split("#", 1)[0].strip().split(" ")[0]
        if word:
            names.add(_norm(re.split(r"[=<>\[;]", word)[0]))
    return names


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "OUT"}
    return {**env, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1", **extra}


def test_dry_run_writes_every_stage_and_judges_no_goal(tmp_path):
    """``gpu_check.sh --dry-run DIR``: facts, the three step benchmarks on a tiny config, run_cost,
    a two-epoch fit read back from its TensorBoard scalars, and the device tests' selection, in
    one JSON (rewritten after each stage) and a log, within a minute (37 s measured on a shared
    2-core machine). A dry run's figures are not GPU figures: no goal is judged."""
    t0 = time.time()
    out = subprocess.run(["bash", str(SCRIPT), "--dry-run", str(tmp_path)], capture_output=True, text=True,
                         timeout=300, env=_env())
    elapsed = time.time() - t0
    assert out.returncode == 0, (out.stdout[-2000:], out.stderr[-2000:], (tmp_path / "gpu_check.log").read_text()[-3000:])
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert (tmp_path / "gpu_check.log").stat().st_size > 0
    assert report["dry_run"] is True and list(report["stages"]) == ["1_facts", "2_steps", "3_run_cost", "4_fit", "5_tests"]
    assert report["stages"]["1_facts"]["torch"] == torch.__version__
    steps = report["stages"]["2_steps"]
    for name in ("wm_step", "controller_step", "tokenizer_step"):
        assert steps[name]["rc"] == 0 and steps[name]["config"] == "tiny", name
        if not steps[name].get("skipped"):
            assert steps[name]["fp32_s_per_step"] > 0 and steps[name]["flops_per_step"] > 0, name
            assert steps[name]["device"] == "cpu" and "aten_ops_per_step" in steps[name], name
    assert steps["wm_step"]["sync_ops_per_step"] == 0 and steps["controller_step"]["sync_ops_per_step"] == 0
    cost = report["stages"]["3_run_cost"]
    assert cost["rc"] == 0 and cost["config"] == "tiny" and "world_model" in cost["hours"]
    fit = report["stages"]["4_fit"]
    assert fit["rc"] == 0 and len(fit["seconds_per_epoch"]) == 2, fit
    assert {"time/world_model_s", "time/controller_s", "time/collect_s"} <= set(fit["per_epoch"])
    assert set(report["goals"]) == {"wm_bf16_mfu", "controller_bf16_mfu", "host_syncs_per_step", "atari100k_hours",
                                    "wm_peak_gpu_memory_gb"}
    assert all(g["met"] is None and "goal" in g and "target" in g for g in report["goals"].values())
    assert report["goals"]["atari100k_hours"]["paper_hours_rtx4090"] == 12.0
    assert any("scipy" in w for w in report["left_out"]["wheels"])
    # stage 5 in a dry run collects the device tests: every DEVICE_TESTS entry names a collected test
    tests = report["stages"]["5_tests"]
    assert tests["rc"] == 0, tests
    listed = (tmp_path / "logs" / "tests.out").read_text()
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import DEVICE_TESTS

    for node in DEVICE_TESTS:
        assert node in listed, f"{node} is not collected: rename it in tests/conftest.py DEVICE_TESTS"
    assert elapsed < 120, f"the dry run took {elapsed:.0f} s (its budget is a minute)"


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here: the real check would run")
def test_without_cuda_the_real_check_skips_every_gpu_stage(tmp_path):
    out = subprocess.run(["bash", str(SCRIPT), "--no-wheels", str(tmp_path)], capture_output=True, text=True,
                         timeout=300, env=_env())
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["dry_run"] is False and report["stages"]["1_facts"]["cuda_available"] is False
    for stage in ("2_steps", "3_run_cost", "4_fit", "5_tests"):
        assert report["stages"][stage]["skipped"] is True and "no CUDA" in report["stages"][stage]["reason"]
    assert all(g["figure"] is None and g["met"] is None for g in report["goals"].values())


def test_the_wheel_list_covers_every_runtime_dependency_the_gpu_image_lacks():
    """pyproject's ``dependencies`` and the extras gpu_check uses (atari; pytest and
    pytest-timeout of dev), and the dependencies of every listed wheel (installed with
    --no-deps), are each in the GPU image, in scripts/device_wheels.txt, or named there as left out."""
    import importlib.metadata as md
    import tomllib

    from packaging.requirements import Requirement

    image = _names(ROOT / "scripts" / "gpu_image_packages.txt")
    wheels_txt = ROOT / "scripts" / "device_wheels.txt"
    wheels, left_out = _names(wheels_txt), _names(wheels_txt, left_out=True)
    assert not wheels & image, f"listed as wheels, but the image has them: {wheels & image}"
    assert not wheels & left_out
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    wanted = [*project["dependencies"], *extras["atari"],
              *(r for r in extras["dev"] if Requirement(r).name in ("pytest", "pytest-timeout"))]
    env = {"python_version": "3.12", "python_full_version": "3.12.0", "sys_platform": "linux",
           "platform_system": "Linux", "platform_machine": "x86_64", "os_name": "posix",
           "implementation_name": "cpython", "platform_python_implementation": "CPython"}
    missing, seen = [], set()
    queue = [(Requirement(r), "pyproject") for r in wanted]
    while queue:
        req, why = queue.pop()
        name = _norm(req.name)
        if name in image or name in left_out:
            continue
        if name not in wheels:
            missing.append(f"{req} (needed by {why})")
            continue
        for extra in [""] + sorted(req.extras):
            key = (name, extra)
            if key in seen:
                continue
            seen.add(key)
            try:
                requires = md.requires(req.name) or []
            except md.PackageNotFoundError:
                continue  # not installed here: its own requirements cannot be read
            for dep in map(Requirement, requires):
                if dep.marker is None or dep.marker.evaluate({**env, "extra": extra}):
                    if dep.marker is not None and "extra" in str(dep.marker) and not extra:
                        continue
                    queue.append((dep, f"{req.name}{f'[{extra}]' if extra else ''}"))
    assert not missing, ("not in the GPU image, scripts/device_wheels.txt or its left-out notes: "
                         + "; ".join(sorted(set(missing))))


def test_downloaded_wheels_match_the_list_and_fit_the_device_machine():
    """.whl/ (scripts/device_wheels.sh, when it has been run here) holds one wheel per listed
    requirement, for Python 3.12 x86-64, under 64 MiB."""
    wheels = sorted((ROOT / ".whl").glob("*.whl")) if (ROOT / ".whl").is_dir() else []
    if not wheels:
        pytest.skip("no .whl/ here (bash scripts/device_wheels.sh downloads it)")
    listed = _names(ROOT / "scripts" / "device_wheels.txt")
    found = {_norm(w.name.split("-")[0]) for w in wheels}
    assert found == listed, (found ^ listed)
    for w in wheels:
        tags = w.name[:-4].split("-")[-3:]
        assert tags[0] in ("py3", "py2.py3", "cp312") and ("x86_64" in tags[2] or tags[2] == "any"), w.name
    assert sum(w.stat().st_size for w in wheels) < 64 * 2**20


@pytest.mark.device
def test_a_16_mixed_fit_trains_every_phase_on_the_test_device(fit_tiny, test_device):
    """``--trainer.precision 16-mixed`` (fp16 with a grad scaler: the agent clips through
    Lightning then) end to end; CUDA only (Lightning runs 16-mixed on GPUs)."""
    if test_device.type != "cuda":
        pytest.skip("16-mixed needs a GPU (SIMULUS_TEST_DEVICE=cuda)")
    cli = fit_tiny("--trainer.precision", "16-mixed", "--data.env.id", "Breakout", "--trainer.callbacks", "[]",
                   "--trainer.logger", "false")
    metrics = cli.trainer.callback_metrics
    for phase in ("tokenizer", "world_model", "controller"):
        assert torch.isfinite(metrics[f"{phase}/loss"]), phase
