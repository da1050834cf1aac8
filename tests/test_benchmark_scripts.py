"""The step benchmarks run (tiny shapes): a preset that breaks is caught here, not on a GPU day."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["--peak-budget", "0.05"]  # a small matmul peak: these tests check the fields, not the figures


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


def test_wm_step_times_a_configs_real_world_model_on_its_replay():
    """``wm_step.py --config tiny``: the tiny config's world model, its batch (4 segments of
    segment_blocks 4) drawn from a replay of real CartPole steps, counted as the presets are."""
    result = _last_json([str(ROOT / "benchmarks" / "wm_step.py"), "--config", "tiny", "--steps", "1", *QUICK,
                         "--precision", "fp32", "--collect", "64"])
    assert result["config"] == "tiny" and result["env"] == "CartPole-v1" and result["collected_steps"] == 64
    assert result["batch"] == 4 and result["blocks"] == 4 and result["tokens_per_block"] == 5  # 4 vector + 1 action
    assert result["fp32_s_per_step"] > 0 and result["flops_per_step"] > 0 and result["mfu_fp32"] > 0
    assert result["aten_ops_per_step"] > result["kernel_ops_per_step"] > 0 and result["sync_ops_per_step"] == 0
    assert result["device"] == "cpu" and result["peak_gpu_memory_gb"] is None and result["bf16_s_per_step"] is None
    # an override reaches the config: the batch from the config's schedule
    wide = _last_json([str(ROOT / "benchmarks" / "wm_step.py"), "--config", "tiny", "--steps", "1", *QUICK, "--precision",
                       "fp32", "--model.schedule.world_model", "{steps: 2, batch_size: 6, start_after: 0}"])
    assert wide["batch"] == 6 and wide["flops_per_step"] > result["flops_per_step"]


def test_controller_step_times_a_configs_real_controller_and_horizon():
    """``controller_step.py --config tiny``: batch 4, burn-in 2 + context 2 frames, horizon 3."""
    result = _last_json([str(ROOT / "benchmarks" / "controller_step.py"), "--config", "tiny", "--steps", "1", *QUICK,
                         "--precision", "fp32"])
    assert result["config"] == "tiny" and result["preset"] is None and result["batch"] == 4
    assert result["horizon"] == 3 and result["burn_in"] == 2 and result["frames_per_segment"] == 4
    assert result["fp32_s_per_step"] > 0 and result["flops_per_step"] > 0 and result["sync_ops_per_step"] == 0
    assert set(result["fp32_share"]) == {"tokenize", "imagine_wm"}
    longer = _last_json([str(ROOT / "benchmarks" / "controller_step.py"), "--config", "tiny", "--steps", "1", *QUICK,
                         "--precision", "fp32", "--horizon", "6"])
    assert longer["horizon"] == 6 and longer["flops_per_step"] > result["flops_per_step"]


def test_tokenizer_step_skips_a_config_without_images_and_times_one_with_them():
    """``tokenizer_step.py --config tiny``: CartPole has no image, so no tokenizer trains: a
    skipped JSON and exit 0; on Breakout frames the tiny tokenizer's real step is timed."""
    skipped = _last_json([str(ROOT / "benchmarks" / "tokenizer_step.py"), "--config", "tiny", "--steps", "1", *QUICK])
    assert skipped["skipped"] is True and "no image observation" in skipped["reason"] and skipped["config"] == "tiny"
    pytest.importorskip("ale_py")
    result = _last_json([str(ROOT / "benchmarks" / "tokenizer_step.py"), "--config", "tiny", "--steps", "1", *QUICK,
                         "--precision", "fp32", "--data.env.id", "Breakout"])
    assert result["skipped"] is False and result["env"] == "Breakout" and result["batch"] == 4
    assert result["fp32_s_per_step"] > 0 and result["flops_per_step"] > 0 and result["mfu_fp32"] > 0
    assert result["aten_ops_per_step"] > 0 and result["perceptual"] is False


def test_step_benchmarks_refuse_cuda_without_a_gpu():
    """Nothing measured on the CPU is reported for a GPU: ``--device cuda`` without one fails, naming why."""
    if torch.cuda.is_available():
        pytest.skip("a GPU is here")
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "wm_step.py"), "--benchmark", "dmc", "--batch",
                          "1", "--device", "cuda"], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert out.returncode != 0 and "no CUDA device" in out.stderr


def test_op_counter_counts_only_device_syncs_on_a_gpu():
    """On a GPU a CPU tensor's ``.item()`` waits for nothing; on the CPU every read-back counts
    (as the CPU benchmarks always have). A copy that stays on the host is no device sync."""
    measure = _script("_measure")
    x = torch.ones(3)

    def step():
        x.sum().item()
        x.clone().cpu()

    with measure.OpCounter("cpu") as cpu:
        step()
    assert cpu.sync_ops == 1 and cpu.sync_names == {"_local_scalar_dense": 1}
    with measure.OpCounter("cuda") as gpu:  # no CUDA tensor is touched: nothing to wait for
        step()
    assert gpu.sync_ops == 0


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


def _script(name: str):
    """A benchmark script imported as a module (its helpers, not its ``main``), with
    benchmarks/ importable as it is when the script runs (its shared ``_probe`` / ``_measure``)."""
    import importlib.util

    if str(ROOT / "benchmarks") not in sys.path:
        sys.path.append(str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the script runs
    spec.loader.exec_module(module)
    return module


def test_dynamics_probe_reads_the_stored_response_to_each_action():
    """The stored one-step response: a least-squares slope per continuous dimension (here
    the features move 0.5 and -2 per unit of action 0, 0 per unit of action 1), or the mean
    change after each discrete action minus the mean of those means (an action never taken:
    a NaN row, left out of the comparison)."""
    import numpy as np

    probe = _script("dynamics_probe")
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (64, 6, 2))
    step = np.stack([0.5 * a[..., 0], -2.0 * a[..., 0]], -1) + 0.3  # drift 0.3 a step whatever the action
    obs = np.concatenate([np.zeros((64, 1, 2)), np.cumsum(step[:, :-1], 1)], 1)
    slope = probe.real_response(obs, a, continuous=True, n_actions=2)
    np.testing.assert_allclose(slope, [[0.5, -2.0], [0.0, 0.0]], atol=1e-9)

    acts = rng.integers(0, 2, (64, 6))  # 0 or 1 of 3 actions: action 2 is never taken
    step = np.where(acts[..., None] == 1, [1.0, 0.0], [-1.0, 0.0]) + 5.0
    obs = np.concatenate([np.zeros((64, 1, 2)), np.cumsum(step[:, :-1], 1)], 1)
    response = probe.real_response(obs, acts, continuous=False, n_actions=3)
    np.testing.assert_allclose(response[:2], [[-1.0, 0.0], [1.0, 0.0]], atol=1e-9)
    assert np.isnan(response[2]).all()

    scale = np.array([1.0, 2.0])
    predicted = np.concatenate([response[:2], [[9.0, 9.0]]])  # the row of the action never taken is left out
    assert probe.compare(predicted, response, scale) == pytest.approx((1.0, 1.0))
    assert probe.compare(-0.5 * predicted, response, scale) == pytest.approx((-1.0, 0.5))
    assert probe.compare(np.zeros((3, 2)), response, scale) == (0.0, 0.0)


def test_dynamics_probe_reads_a_runs_world_model_and_critic(fit_tiny, tiny_config, tmp_path):
    """benchmarks/dynamics_probe.py on a tiny CartPole run (2 epochs of 40 steps): an open-loop
    error per step for each prime and a copy baseline, a response row per discrete action (centred: they
    sum to 0), and the critic against stored returns."""
    import numpy as np

    fit_tiny("--trainer.callbacks", "[]", "--trainer.logger", "false")
    result = _last_json([str(ROOT / "benchmarks" / "dynamics_probe.py"), "--config", tiny_config,
                         "--checkpoint", str(tmp_path / "run" / "checkpoints" / "last.ckpt"),
                         "--segments", "8", "--horizon", "3", "--mc-steps", "5"])
    assert result["context"] == 2 and result["horizon"] == 3 and result["features"] == 4
    assert 1 <= result["segments"] <= 8
    loop = result["open_loop"]  # primed with the context (2) and the training segment length (4)
    assert loop["primes"] == [2, 4] and len(loop["mae"]) == 2 and len(loop["copy_mae"]) == 3
    assert all(len(m) == 3 and min(m) >= 0 for m in loop["mae"]) and min(loop["copy_mae"]) >= 0
    response = result["action_response"]
    assert response["kind"] == "discrete" and np.array(response["predicted"]).shape == (2, 4)
    np.testing.assert_allclose(np.array(response["predicted"]).sum(0), 0.0, atol=1e-4)
    assert -1.0 <= response["response_cosine"] <= 1.0 and response["response_gain"] >= 0
    critic = result["critic"]
    assert 1 <= critic["count"] <= 8 and critic["mc_steps"] == 5 and critic["return_mean"] > 0
    assert critic["corr"] is None or -1.0 <= critic["corr"] <= 1.0


def test_termination_probe_compares_imagined_and_stored_terminations(fit_tiny, tiny_config, tmp_path):
    """benchmarks/termination_probe.py on a tiny CartPole run (2 epochs of 40 steps): per step, the
    stored termination rate, the teacher-forced and open-loop p(d) on the same steps (equal at the
    first step: both see only real blocks there), token agreement, and the controller's rollouts."""
    import numpy as np

    fit_tiny("--trainer.callbacks", "[]", "--trainer.logger", "false")
    result = _last_json([str(ROOT / "benchmarks" / "termination_probe.py"), "--config", tiny_config,
                         "--checkpoint", str(tmp_path / "run" / "checkpoints" / "last.ckpt"),
                         "--segments", "8", "--horizon", "3"])
    assert result["context"] == 2 and result["horizon"] == 3
    replay = result["replay"]
    assert replay["steps"] == 80 and replay["terminal_steps"] >= 1
    assert replay["rate"] == round(replay["terminal_steps"] / 80, 5) and 0.0 <= replay["survival"] <= 1.0
    stored = result["stored_actions"]
    assert stored["segments"] == 8 and stored["count"][0] == 8 and stored["count"] == sorted(stored["count"], reverse=True)
    assert len(stored["rate"]) == len(stored["p_open"]) == len(stored["p_teacher"]) == 3
    np.testing.assert_allclose(stored["p_open"][0], stored["p_teacher"][0], atol=1e-4)
    assert list(stored["token_agreement"]) == ["vector"]
    assert all(a is None or 0.0 <= a <= 1.0 for a in stored["token_agreement"]["vector"])
    imagined = result["imagination"]
    assert imagined["rollouts"] == 8 and set(imagined) == {"rollouts", "policy", "random", "held 0", "held 1"}
    for actor in ("policy", "random", "held 0", "held 1"):
        a = imagined[actor]
        assert len(a["p"]) == len(a["p_alive"]) == 3 and all(0.0 <= p <= 1.0 for p in a["p"]), actor
        assert 0.0 <= a["survival"] <= 1.0 and a["p_alive"][0] == a["p"][0], actor  # step 0: every rollout alive


def test_termination_probe_survival_counts_terminations_inside_the_horizon():
    """A start survives unless its episode terminates within the horizon; an episode cut by a
    time limit, or still open, survives."""
    import numpy as np

    probe = _script("termination_probe")

    from simulus.data.buffer import ReplayBuffer
    from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

    # episodes [0..3] terminated at 3, [4..5] truncated at 5, [6..9] open
    buffer = ReplayBuffer(ObsSpec((ModalitySpec("vector", (1,)),)), ActionSpec("discrete", 2), capacity=10)
    for t in range(10):
        buffer.add({"vector": np.zeros(1, np.float32)}, 0, 0.0, t == 3, t == 5)
    assert probe.survival(buffer, np.array([0, 1, 2]), 2) == pytest.approx(2 / 3)  # start 2's steps 2, 3 end it
    assert probe.survival(buffer, np.array([3, 4, 8]), 2) == pytest.approx(2 / 3)  # 3 ends at once; 4 cut; 8 open
    np.testing.assert_array_equal(probe.context_starts(buffer, 2, newer=False), [1, 2, 3, 5, 7, 8, 9])
    np.testing.assert_array_equal(probe.context_starts(buffer, 2, newer=True), [5, 7, 8, 9])


def test_episode_ends_tells_a_fallen_pole_from_a_cart_off_the_track():
    """CartPole's two ways to end: the pole past 12 degrees, the cart past 2.4 (or both); a
    time limit is no termination; an env without CartPole's thresholds only 'terminated'."""
    import math
    from types import SimpleNamespace

    ends = _script("episode_ends").end_cause
    cart = SimpleNamespace(x_threshold=2.4, theta_threshold_radians=12 * 2 * math.pi / 360)
    cart.state = (2.41, 0.1, math.radians(3.0), 0.0)
    assert ends(cart, True, False) == ("position", 2.41, pytest.approx(3.0))
    cart.state = (0.2, 0.0, math.radians(-12.5), -1.0)
    assert ends(cart, True, False)[0] == "angle"
    cart.state = (-2.5, 0.0, math.radians(13.0), 0.0)
    assert ends(cart, True, False)[0] == "both"
    cart.state = (0.0, 0.0, 0.0, 0.0)
    assert ends(cart, False, True) == ("time limit", 0.0, 0.0)
    assert ends(SimpleNamespace(), True, False) == ("terminated", None, None)


def test_episode_ends_reads_a_runs_test_episodes(fit_tiny, tiny_config, tmp_path):
    """benchmarks/episode_ends.py on a tiny CartPole run: one end per episode, in the order of
    the returns, each CartPole termination by the angle or the position at the limits."""
    fit_tiny("--trainer.callbacks", "[]", "--trainer.logger", "false")
    result = _last_json([str(ROOT / "benchmarks" / "episode_ends.py"), "--config", tiny_config,
                         "--checkpoint", str(tmp_path / "run" / "checkpoints" / "last.ckpt"),
                         "--episodes", "5", "--num-envs", "2"])
    assert result["episodes"] == 5 and len(result["returns"]) == len(result["ends"]) == len(result["x"]) == 5
    assert sum(result["causes"].values()) == 5 and set(result["causes"]) <= {"angle", "position", "both", "time limit"}
    assert result["mean_return"] == pytest.approx(sum(result["returns"]) / 5, abs=1e-3)
    for cause, x, angle in zip(result["ends"], result["x"], result["angle_deg"]):
        assert cause != "angle" or abs(angle) >= 12.0
        assert cause != "position" or abs(x) >= 2.4


def test_termination_probe_where_keeps_the_starts_whose_feature_lies_in_the_range():
    """--where FEATURE LOW HIGH (repeatable, all must hold) selects stored-action starts by the
    vector observation; a range nothing falls in, a bad feature or no vector is an error."""
    import numpy as np

    probe = _script("termination_probe")

    from simulus.data.buffer import ReplayBuffer
    from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

    buffer = ReplayBuffer(ObsSpec((ModalitySpec("vector", (2,)),)), ActionSpec("discrete", 2), capacity=6)
    for t in range(6):
        buffer.add({"vector": np.array([t * 0.5, (-1.0) ** t], np.float32)}, 0, 0.0, False, False)
    starts = np.arange(6)
    np.testing.assert_array_equal(probe.select_where(buffer, starts, []), starts)
    np.testing.assert_array_equal(probe.select_where(buffer, starts, [["0", "1.0", "2.5"]]), [2, 3, 4])
    np.testing.assert_array_equal(probe.select_where(buffer, starts, [["0", "1.0", "2.5"], ["1", "0", "inf"]]), [2, 4])
    with pytest.raises(SystemExit, match="no stored start matches"):
        probe.select_where(buffer, starts, [["0", "5", "6"]])
    with pytest.raises(SystemExit, match="out of range"):
        probe.select_where(buffer, starts, [["2", "0", "1"]])
    grid = ReplayBuffer(ObsSpec((ModalitySpec("grid", (2, 2), (3, 2)),)), ActionSpec("discrete", 2), capacity=2)
    with pytest.raises(SystemExit, match="no vector observation"):
        probe.select_where(grid, starts[:1], [["0", "0", "1"]])


def test_controller_only_trains_the_controller_alone_from_a_checkpoint(fit_tiny, tiny_config, tmp_path):
    """benchmarks/controller_only.py on a tiny CartPole run: a measurement before the first update
    and after every ``--every``, the run's optimiser state loaded, and nothing written to the run."""
    fit_tiny("--trainer.callbacks", "[]", "--trainer.logger", "false")
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    before = sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "run").rglob("*"))
    stamp = ckpt.stat().st_mtime_ns
    result = _last_json([str(ROOT / "benchmarks" / "controller_only.py"), "--config", tiny_config,
                         "--checkpoint", str(ckpt), "--updates", "3", "--every", "2", "--episodes", "2",
                         "--rollouts", "4", "--batch-size", "4"])
    assert result["updates"] == 3 and result["batch_size"] == 4
    assert [c["updates"] for c in result["curve"]] == [0, 2, 3]
    assert all(c["real_mean"] >= 1 and 0.0 <= c["imagined_survival"] <= 1.0 for c in result["curve"])
    assert sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "run").rglob("*")) == before
    assert ckpt.stat().st_mtime_ns == stamp


def test_controller_only_continues_the_runs_controller_optimiser(fit_tiny, tiny_config, tmp_path):
    """The controller's AdamW state comes from the checkpoint (its step count is the run's
    controller updates), not a fresh optimiser; its lr from the config (an override applies)."""
    fit_tiny("--trainer.callbacks", "[]", "--trainer.logger", "false")
    from simulus.visualize import load_run

    ckpt = str(tmp_path / "run" / "checkpoints" / "last.ckpt")
    agent, _, state = load_run(tiny_config, ckpt, "--model.optim.controller.lr", "0.00005", with_state=True)
    opt = _script("controller_only").controller_optimizer(agent, state)
    assert {g["lr"] for g in opt.param_groups} == {0.00005}
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)["optimizer_states"]
    steps = {float(s["step"]) for s in opt.state_dict()["state"].values()}
    assert len(steps) == 1 and steps.pop() > 0
    assert opt.state_dict()["state"].keys() == saved[list(agent.active_phases).index("controller")]["state"].keys()


def test_consecutive_changes_split_token_changes_by_whether_the_patch_changed():
    """consecutive_changes: identical consecutive frames change no token; a pair across an
    episode boundary is not a pair; a frame that differs in one patch counts that patch as moving
    (its neighbours' tokens may change too: the encoder sees past a patch)."""
    from simulus.nn.tokenizers.image import ImageTokenizer, ImageTokenizerConfig

    study = _script("pole_token_sweep")  # vq_pole_study.py counts with the same function
    assert _script("vq_pole_study").consecutive_changes.__module__ == "pole_token_sweep"
    torch.manual_seed(0)
    tok = ImageTokenizer(ImageTokenizerConfig(base_channels=8, channel_mult=[1, 1, 1, 1, 1], embed_dim=8,
                                              codebook_size=16, perceptual_weight=0.0)).eval()
    a = torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8)
    b = a.clone()
    b[:16, :16] = 255 - b[:16, :16]  # the top-left patch of the 4x4 grid changes
    same = study.consecutive_changes(tok, torch.stack([a, a, b]), torch.tensor([True, False, True]))
    assert same["pairs"] == 1 and same["static_patches"] == 1.0  # a -> b crosses an episode boundary
    assert same["static_change"] == 0.0 and same["moving_change"] is None
    moved = study.consecutive_changes(tok, torch.stack([a, b]), torch.tensor([True, False]))
    assert moved["pairs"] == 1 and moved["static_patches"] == 15 / 16 and moved["moving_change"] in (0.0, 1.0)


def test_pole_token_sweep_renders_the_angles_and_reads_a_pixel_runs_tokens(tmp_path):
    """benchmarks/pole_token_sweep.py: the rendered sweep moves the pole (and only by a few
    pixels a degree), and on a 1-epoch pixel run it reports one token set per angle."""
    pytest.importorskip("pygame")
    pytest.importorskip("cv2")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    frames = _script("pole_token_sweep").render_sweep(64, 0.0, [0.0, 6.0, 12.0])
    assert frames.shape == (3, 64, 64, 3) and frames.dtype == torch.uint8
    moved = [int(((frames[i].int() - frames[i + 1].int()).abs().sum(-1) > 25).sum()) for i in range(2)]
    assert all(0 < m < 200 for m in moved), moved
    run = tmp_path / "px"
    subprocess.run([sys.executable, "-m", "simulus.cli", "fit", "--config",
                    str(ROOT / "configs" / "suite" / "cartpole_pixels.yaml"), "--trainer.default_root_dir", str(run),
                    "--trainer.max_epochs", "1", "--model.schedule.collection_epochs", "1",
                    "--model.schedule.env_steps_per_epoch", "40",
                    "--model.schedule.tokenizer", "{steps: 2, batch_size: 8, start_after: 0}",
                    "--model.schedule.world_model", "{steps: 1, batch_size: 4, start_after: 1}",
                    "--model.schedule.controller", "{steps: 1, batch_size: 4, start_after: 2}",
                    "--trainer.callbacks", "[]", "--trainer.logger", "false", "--trainer.enable_progress_bar", "false"],
                   check=True, capture_output=True, timeout=600, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    result = _last_json([str(ROOT / "benchmarks" / "pole_token_sweep.py"), "--config", str(run / "config.yaml"),
                         "--checkpoint", str(run / "checkpoints" / "last.ckpt"), "--degrees", "0", "8", "16",
                         "--cart-x", "0", "--pairs", "8"])
    pairs = result["stored_pairs"]  # 8 consecutive stored frames of the replay's newer half
    assert pairs["pairs"] == 8 and 0.0 <= pairs["static_patches"] <= 1.0 and 1 <= pairs["codes_per_position"] <= 16
    sweep = result["sweeps"]["0.0"]
    assert len(sweep["tokens"]) == 3 and all(len(t) == 16 for t in sweep["tokens"])  # 4x4 tokens a frame
    assert 1 <= sweep["distinct"] <= 3 and len(sweep["changes"]) == 2
    # pole_action_probe.py on the same run: every input is scored and played
    probe = _last_json([str(ROOT / "benchmarks" / "pole_action_probe.py"), "--config", str(run / "config.yaml"),
                        "--checkpoint", str(run / "checkpoints" / "last.ckpt"), "--episodes", "4",
                        "--test-episodes", "1", "--inputs", "tokens", "lean"])
    assert probe["gap"] == 4 and probe["samples"] > 0 and probe["test_samples"] > 0
    for scores in probe["inputs"].values():
        assert 0.0 <= scores["accuracy"] <= 1.0 and 8 <= scores["return"] <= 500


def test_sweep_stats_blind_degrees_is_the_widest_span_of_one_token_set():
    """pole_token_sweep.sweep_stats: ``blind_degrees`` spans the angles whose tokens do not
    change (a tokenizer blind to the whole sweep reads its full width; one changing at every
    step reads 0)."""
    stats = _script("pole_token_sweep").sweep_stats
    degrees = [0.0, 2.0, 4.0, 6.0, 8.0]
    tokens = torch.tensor([[1, 1], [1, 1], [1, 2], [1, 2], [1, 2]])
    assert stats(tokens, degrees) == {"distinct": 2, "changes": [0, 1, 0, 0], "blind_degrees": 4.0}
    assert stats(torch.zeros(5, 2, dtype=torch.long), degrees)["blind_degrees"] == 8.0
    assert stats(torch.arange(5)[:, None], degrees)["blind_degrees"] == 0.0


def test_cartpole_state_policies_need_the_angular_velocity_to_pass_200():
    """benchmarks/cartpole_state_policies.py: on the true state, pushing towards the lean
    stays far below the pixel task's 200 and angle + angular velocity balances; with the
    angle rounded to 0.5 degrees, its one-step difference (a memory of the previous frame)
    passes 200 where the rounded angle alone does not."""
    pytest.importorskip("gymnasium")
    result = _last_json([str(ROOT / "benchmarks" / "cartpole_state_policies.py"), "--episodes", "10",
                         "--degrees", "0.5"])
    policies = result["policies"]
    assert policies["sign(angle)"][0] < 100 < 450 < policies["sign(angle + 0.5 angular velocity)"][0]
    (row,) = result["rounded"]
    assert row["degrees"] == 0.5 and row["angle_only"] < 100 < 200 < row["angle_and_difference"]


def test_pole_action_probe_pairs_each_frame_with_the_one_gap_steps_earlier_in_its_episode():
    """pole_action_probe.Inputs.pairs: the earlier frame is ``gap`` steps back, or the
    episode's first frame where the episode is younger; ``lean`` reads the later frame alone."""
    pairs = _script("pole_action_probe").Inputs.pairs
    x = torch.arange(7.0)[:, None]  # frame i's feature is i
    starts = torch.tensor([True, False, False, False, True, False, False])  # episodes 0..3 and 4..6
    out = pairs(x, starts, "tokens", 2)
    assert out[:, 0].tolist() == [0, 0, 0, 1, 4, 4, 4] and out[:, 1].tolist() == list(range(7))
    assert torch.equal(pairs(x, starts, "lean", 2), x)
    assert _script("pole_action_probe").solution(torch.tensor([0.0, 0.0, 0.01, -0.1]).numpy()) == 0


def test_pole_action_probe_cart_window_follows_the_cart():
    """pole_action_probe.cart_window: the same pole seen at two cart positions gives the same
    window, and the window holds the pole (dark pixels) at both."""
    pytest.importorskip("pygame")
    pytest.importorskip("cv2")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import numpy as np

    from simulus.envs.pixels import make_pixel_env

    env = make_pixel_env("CartPole-v1", {"size": 64})
    env.reset(seed=0)
    frames = []
    for x in (-0.9, 0.9):  # 12 of the frame's 64 columns apart: whole pixels at 64 / 4.8 a unit
        env.unwrapped.state = np.array([x, 0.0, 0.15, 0.0])
        frames.append(env.observation(env.unwrapped.render()))
    env.close()
    window = _script("pole_action_probe").cart_window(torch.from_numpy(np.stack(frames)), torch.tensor([-0.9, 0.9]))
    assert window.shape == (2, 28, 16)
    assert (window[0] < 200).sum() > 20 and (window[0] - window[1]).abs().max() < 40


def test_vq_pole_study_saves_a_tokenizer_that_pole_action_probe_reads(tmp_path):
    """vq_pole_study.py --save writes {config, state_dict} (and refuses to overwrite it);
    pole_action_probe.py --tokenizer probes that tokenizer without a run."""
    pytest.importorskip("pygame")
    pytest.importorskip("cv2")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    saved = tmp_path / "tok.pt"
    study = [str(ROOT / "benchmarks" / "vq_pole_study.py"), "--frames", "64", "--updates", "2", "--batch", "8",
             "--pairs", "16", "--degrees", "0", "8", "--cart-x", "0", "--save", str(saved)]
    result = _last_json(study)
    assert result["saved"] == str(saved) and saved.is_file()
    before = saved.read_bytes()
    again = subprocess.run([sys.executable, *study], capture_output=True, text=True, timeout=600,
                           env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert again.returncode != 0 and "exists" in again.stderr and saved.read_bytes() == before
    tok = _script("vq_pole_study").load_tokenizer(str(saved))
    assert tok.config.codebook_size == 128 and not tok.training
    probe = _last_json([str(ROOT / "benchmarks" / "pole_action_probe.py"), "--tokenizer", str(saved),
                        "--episodes", "4", "--test-episodes", "1", "--inputs", "tokens"])
    assert set(probe["inputs"]) == {"tokens"} and 8 <= probe["inputs"]["tokens"]["return"] <= 500


def test_learning_suite_places_evals_after_collection_by_epoch_and_prints_the_specified_json(tmp_path):
    """An image task that trains on after collecting (as configs/atari.yaml) evaluates several
    times at 50K env steps: the figure spreads those by epoch; the printed JSON keeps the issue's
    fields only, with the curve's env steps as measured."""
    suite = _script("learning_suite")
    curve = [{"epoch": e, "env_steps": min(e, 125) * 400, "mean_return": float(e)} for e in (10, 120, 130, 150)]
    run = tmp_path / "cartpole_pixels" / "seed_0"
    run.mkdir(parents=True)
    (run / "results.json").write_text(json.dumps({
        "env_steps": 50_000, "final_mean_return": 210.0, "eval_curve": curve, "wall_time_s": 5.0,
        "config": {"trainer": {"max_epochs": 150}}}))
    row = suite.row_of(suite.TASKS["cartpole_pixels"], 0, tmp_path)
    assert row["curve"] == [[4000, 10.0], [48000, 120.0], [50000, 130.0], [50000, 150.0]]
    xs, ys, after = suite.plot_points(row)
    assert xs == [4000, 48000, 52000, 60000, 60000] and ys[-1] == 210.0 and after == 2
    # a task that stops when collection does: the final point sits at its last env step
    row = {**row, "curve": row["curve"][:2], "_eval_epochs": [10, 120], "_max_epochs": 125}
    assert suite.plot_points(row) == ([4000, 48000, 50000], [10.0, 120.0, 210.0], 0)
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "learning_suite.py"), "--collect", "--tasks",
                          "cartpole_pixels", "--seeds", "0", "--root", str(tmp_path), "--png", str(tmp_path / "c.png")],
                         capture_output=True, text=True, check=True)
    rows = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(rows[0]) == {"task", "seed", "env_steps", "final_mean_return", "goal", "met", "wall_s", "curve",
                            "resumed"}
    assert rows[0]["met"] and (tmp_path / "c.png").is_file()
