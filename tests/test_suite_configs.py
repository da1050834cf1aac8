"""The learning suite's configs (configs/suite/): ``_base_`` inheritance, one shared
base, and a short smoke fit of each task so that a config that breaks is caught here."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from functools import lru_cache
from pathlib import Path

import pytest
import yaml

from simulus.cli import SimulusCLI, expand_config_args, load_config_file

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "configs" / "suite"
TASKS = ("cartpole", "dmc_cartpole_balance", "minigrid_empty_6x6", "cartpole_pixels", "dmc_cartpole_balance_pixels")
# Tasks whose env renders MuJoCo frames: built in a subprocess under MUJOCO_GL=egl (scripts/test.sh
# exports MUJOCO_GL=disabled, and dm_control reads it once, on import).
RENDERS = {"dmc_cartpole_balance_pixels"}
# Kind files (configs/suite/kinds/): what a kind of task sets beyond the base, named by a task
# after it (``_base_: [base.yaml, kinds/<kind>.yaml]``).
KINDS = tuple(sorted(p.stem for p in (SUITE / "kinds").glob("*.yaml")))

# What a task's own file may set: its environment, its budget, and what the paper's
# benchmark configs already vary per benchmark (SPEC 1 table).
PER_TASK = {
    ("trainer", "max_epochs"), ("trainer", "callbacks"), ("data", "env"), ("data", "epsilon"),
    ("model", "schedule", "collection_epochs"), ("model", "schedule", "critic_warmup_epochs"),
    ("model", "world_model", "context"), ("model", "controller", "shared_backbone"),
    ("model", "imagination", "horizon"), ("model", "imagination", "reward_intrinsic"),
    ("model", "imagination", "reward_extrinsic"),
    ("model", "schedule", "tokenizer", "start_after"), ("model", "schedule", "world_model", "start_after"),
    ("model", "schedule", "controller", "start_after"), ("model", "schedule", "world_model", "batch_size"),
    ("model", "schedule", "world_model", "steps"),
    ("model", "world_model", "segment_blocks"),
}


def _leaves(tree: dict, prefix: tuple = ()) -> list[tuple]:
    out = []
    for key, value in tree.items():
        if isinstance(value, dict) and prefix + (key,) not in PER_TASK:
            out += _leaves(value, prefix + (key,))
        else:
            out.append(prefix + (key,))
    return out


def test_base_merges_key_by_key_and_lists_replace(tmp_path):
    (tmp_path / "base.yaml").write_text("a: {b: 1, c: [1, 2]}\nd: 3\n")
    (tmp_path / "mid.yaml").write_text("_base_: base.yaml\na: {c: [9]}\n")
    (tmp_path / "top.yaml").write_text("_base_: mid.yaml\na: {e: 5}\nd: 4\n")
    assert load_config_file(tmp_path / "top.yaml") == {"a": {"b": 1, "c": [9], "e": 5}, "d": 4}
    args = expand_config_args(["fit", "--config", str(tmp_path / "top.yaml"), "--x", "1"])
    assert args[:2] == ["fit", "--config"] and yaml.safe_load(args[2])["d"] == 4 and args[3:] == ["--x", "1"]
    plain = tmp_path / "plain.yaml"
    plain.write_text("d: 1\n")
    assert expand_config_args(["--config", str(plain)]) == ["--config", str(plain)]  # unchanged


def test_base_errors_name_the_file(tmp_path):
    (tmp_path / "loop.yaml").write_text("_base_: loop.yaml\n")
    with pytest.raises(ValueError, match="loops back"):
        load_config_file(tmp_path / "loop.yaml")
    (tmp_path / "missing.yaml").write_text("_base_: nowhere.yaml\n")
    with pytest.raises(FileNotFoundError, match="nowhere.yaml"):
        load_config_file(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("_base_: base.yaml\na: [1\n")
    with pytest.raises(ValueError, match="bad.yaml"):
        load_config_file(tmp_path / "bad.yaml")


@pytest.mark.parametrize("task", TASKS)
def test_task_files_set_only_what_their_environment_dictates(task):
    own = yaml.safe_load((SUITE / f"{task}.yaml").read_text())
    bases = own.pop("_base_")
    assert bases == "base.yaml" or (bases[0] == "base.yaml" and len(bases) == 2
                                    and bases[1] in [f"kinds/{k}.yaml" for k in KINDS]), bases
    extra = [".".join(leaf) for leaf in _leaves(own) if leaf not in PER_TASK]
    assert not extra, f"{task}.yaml sets {extra}: shared settings belong in configs/suite/base.yaml"


@pytest.mark.parametrize("kind", KINDS)
def test_kind_files_set_only_what_the_benchmarks_vary(kind):
    own = yaml.safe_load((SUITE / "kinds" / f"{kind}.yaml").read_text())
    assert "_base_" not in own, "a kind file is named after base.yaml by its tasks; it extends nothing"
    extra = [".".join(leaf) for leaf in _leaves(own) if leaf not in PER_TASK or leaf == ("data", "env")]
    assert not extra, f"kinds/{kind}.yaml sets {extra}: shared settings belong in base.yaml, the env in a task file"
    assert any(f"kinds/{kind}.yaml" in (SUITE / f"{t}.yaml").read_text() for t in TASKS), f"no task uses {kind}"


@lru_cache(maxsize=1)
def _egl_problem() -> str | None:
    """None where dm_control renders under MUJOCO_GL=egl, else the error's last line."""
    code = ("import os\nfrom dm_control import suite\nenv = suite.load('cartpole', 'balance')\nenv.reset()\n"
            "assert env.physics.render(16, 16, camera_id=0).shape == (16, 16, 3)\nos._exit(0)\n")
    probe = subprocess.run([sys.executable, "-c", code], env={**os.environ, "MUJOCO_GL": "egl"},
                           capture_output=True, text=True, timeout=120)
    return None if probe.returncode == 0 else (probe.stderr.strip().splitlines() or ["?"])[-1]


def _needs_egl(task: str) -> dict[str, str]:
    """The environment a task's subprocess runs in: MUJOCO_GL=egl for a task that renders (skips
    where EGL cannot render), nothing for the others."""
    if task not in RENDERS:
        return {}
    pytest.importorskip("dm_control")
    problem = _egl_problem()
    if problem:
        pytest.skip(f"{task} renders MuJoCo frames and MUJOCO_GL=egl cannot render here (Debian: libegl1, "
                    f"libgl1-mesa-dri): {problem}")
    return {**os.environ, "MUJOCO_GL": "egl", "PYTHONWARNINGS": "ignore"}


@pytest.mark.parametrize("task", TASKS)
def test_task_configs_parse_and_schedules_are_consistent(task):
    # the budget is collected; the CartPole image task then trains on its frozen replay for a fifth more
    # epochs, as configs/atari.yaml does (600 epochs, 500 collecting); the others end when collection does
    ratio = 1.2 if task == "cartpole_pixels" else 1.0
    check = textwrap.dedent(f"""
        cli.model.schedule.validate(cli.trainer.max_epochs)
        assert cli.trainer.max_epochs == round({ratio} * cli.model.schedule.collection_epochs)
        assert cli.model.world_model_cfg.retnet.d_model == 64  # the shared base
        """)
    env = _needs_egl(task)
    if not env:
        cli = SimulusCLI(args=["--config", str(SUITE / f"{task}.yaml")], run=False)
        exec(check, {"cli": cli})
        return
    code = (f"import os\nfrom simulus.cli import SimulusCLI\n"
            f"cli = SimulusCLI(args=['--config', {str(SUITE / f'{task}.yaml')!r}], run=False)\n{check}os._exit(0)\n")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.mark.parametrize("task", TASKS)
def test_suite_task_smoke_fit(task, tmp_path):
    """A few epochs of each task, shrunk the same way for every task."""
    if task == "dmc_cartpole_balance":
        pytest.importorskip("dm_control")
    if task == "minigrid_empty_6x6":
        pytest.importorskip("minigrid")
    if task == "cartpole_pixels":
        pytest.importorskip("pygame")
        pytest.importorskip("cv2")
    env = _needs_egl(task)
    epochs = 3
    args = [
        "fit", "--config", str(SUITE / f"{task}.yaml"), "--trainer.default_root_dir", str(tmp_path),
        "--trainer.max_epochs", str(epochs), "--trainer.enable_progress_bar", "false",
        "--trainer.logger", "false",
        "--model.schedule.env_steps_per_epoch", "40", "--model.schedule.collection_epochs", str(epochs),
        "--model.schedule.tokenizer", "{steps: 2, batch_size: 8, start_after: 0}",
        "--model.schedule.world_model", "{steps: 2, batch_size: 4, start_after: 1}",
        "--model.schedule.controller", "{steps: 2, batch_size: 4, start_after: 2}",
        "--model.schedule.critic_warmup_epochs", "0",
        "--model.imagination.burn_in", "2", "--model.imagination.horizon", "3",
        "--model.world_model.segment_blocks", "4",
        "--trainer.callbacks", "[{class_path: simulus.evaluation.callback.EvaluationCallback, init_args: "
        "{every_n_epochs: 3, episodes: 2, final_episodes: 2, num_envs: 2, max_episode_steps: 30}}]",
    ]
    if env:  # a fresh process, where dm_control first reads MUJOCO_GL=egl
        proc = subprocess.run([sys.executable, "-m", "simulus.cli", *args], env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    else:
        SimulusCLI(args=args)
    result = json.loads((tmp_path / "results.json").read_text())
    assert result["env_steps"] == 40 * epochs and len(result["final_returns"]) == 2


def _learning_suite():
    import importlib.util

    spec = importlib.util.spec_from_file_location("learning_suite", ROOT / "benchmarks" / "learning_suite.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up while they are made
    spec.loader.exec_module(module)
    return module


def test_learning_suite_reads_dreamerv3_s_dmc_vision_curves_for_cartpole_balance():
    suite = _learning_suite()
    task = suite.TASKS["dmc_cartpole_balance_pixels"]
    assert task.config.is_file() and task.goal == 700.0 and task.budget_env_steps == 100_000
    curves = suite.baseline_curves(task)
    if curves is None:
        pytest.skip(f"{task.baseline.file} is in none of {[str(d) for d in suite.BASELINE_DIRS]}")
    assert len(curves) == 10 and sorted(c["seed"] for c in curves) == list(range(10))
    assert all(c["env_steps"][:2] == [10_000.0, 20_000.0] and len(c["env_steps"]) == len(c["score"]) for c in curves)
    xs, mean, low, high = suite.baseline_band(curves, task.budget_env_steps)
    assert xs[-1] == task.budget_env_steps and all(lo <= m <= hi for m, lo, hi in zip(mean, low, high))
    # the task's marks are DreamerV3's means at 50K and 100K env steps
    assert [round(mean[xs.index(x)]) for x in (50_000, 100_000)] == [round(m) for m in task.marks] == [591, 945]


def test_learning_suite_reports_where_each_seed_first_reaches_the_marks(tmp_path):
    suite = _learning_suite()
    assert suite.first_reaches([(10, 1.0), (20, 5.0), (30, 4.0)], 4.5) == 20
    assert suite.first_reaches([(10, 1.0)], 4.5) is None
    assert suite.mujoco_gl(suite.TASKS["dmc_cartpole_balance_pixels"], "disabled") == "egl"
    assert suite.mujoco_gl(suite.TASKS["dmc_cartpole_balance_pixels"], "osmesa") == "osmesa"
    assert suite.mujoco_gl(suite.TASKS["dmc_cartpole_balance"], None) == "disabled"
    run = tmp_path / "dmc_cartpole_balance_pixels" / "seed_0"
    run.mkdir(parents=True)
    curve = [{"epoch": e, "env_steps": e * 400, "mean_return": 10.0 * e} for e in (10, 60, 100)]
    (run / "results.json").write_text(json.dumps({  # agent steps: the rows count env steps, 2 an agent step
        "env_steps": 50_000, "final_mean_return": 950.0, "eval_curve": curve, "wall_time_s": 5.0,
        "config": {"trainer": {"max_epochs": 125}}}))
    baselines = tmp_path / "baselines"
    (baselines / "dmc_vision").mkdir(parents=True)
    (baselines / "dmc_vision" / "dreamerv3_curves.json").write_text(json.dumps({"cartpole-balance": [
        {"seed": s, "env_steps": [50_000, 100_000], "score": [500.0 + s, 900.0 + s]} for s in range(3)]}))
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "learning_suite.py"), "--collect", "--tasks",
                          "dmc_cartpole_balance_pixels", "--seeds", "0", "--root", str(tmp_path), "--png",
                          str(tmp_path / "c.png"), "--baselines", str(baselines)],
                         capture_output=True, text=True, check=True)
    (row,) = json.loads(out.stdout.strip().splitlines()[-1])
    assert row["curve"] == [[8_000, 100.0], [48_000, 600.0], [80_000, 1000.0]] and row["env_steps"] == 100_000
    assert row["first_reaches"] == {"591": 48_000, "945": 80_000}
    assert "DreamerV3 (3 seeds) first reaches 591 at [100000, 100000, 100000]" in out.stdout
    assert "DreamerV3 (3 seeds) first reaches 945 at [None, None, None]" in out.stdout
    assert (tmp_path / "c.png").is_file()


def test_learning_suite_resumes_a_stopped_run_and_adds_up_its_wall_time(tmp_path, monkeypatch):
    """A run with a checkpoint and no result (its session ended) continues with --ckpt_path last;
    its wall time adds the earlier invocation's, and its row says it was resumed."""
    suite = _learning_suite()
    task = suite.TASKS["cartpole"]
    run = tmp_path / "cartpole" / "seed_0"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "epoch=3-step=80.ckpt").write_bytes(b"")
    (run / "wall_s.txt").write_text("100.0\n")
    seen = []

    def fake_fit(cmd, **kwargs):
        seen.append(cmd)
        curve = [{"epoch": 10, "env_steps": 4000, "mean_return": 450.0}]
        (run / "results.json").write_text(json.dumps({"env_steps": 20_000, "final_mean_return": 480.0,
                                                      "eval_curve": curve, "wall_time_s": 5.0}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(suite.subprocess, "run", fake_fit)
    wall = suite.train(task, 0, tmp_path, [], None, False)
    assert seen[0][-2:] == ["--ckpt_path", "last"]
    assert 100.0 <= wall < 110.0 and float((run / "wall_s.txt").read_text()) == pytest.approx(wall, abs=0.1)
    row = suite.row_of(task, 0, tmp_path)
    assert row["resumed"] == 1 and row["final_mean_return"] == 480.0
    # a run with its result is not trained again; a fresh one gets no --ckpt_path
    assert suite.train(task, 0, tmp_path, [], None, False) is None
    fresh = tmp_path / "cartpole" / "seed_1"
    run = fresh
    suite.train(task, 1, tmp_path, [], None, False)
    assert "--ckpt_path" not in seen[-1]
