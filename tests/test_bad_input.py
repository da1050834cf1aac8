"""Bad input gets a named error (issue 12): what was wrong, where, and how to fix it.

Every case runs through the code a user hits (``SimulusCLI`` / ``simulus fit``, the
env builders, collection), and asserts the error's type and the words that name
the problem. Cases that need a finished run share one tiny run."""

from __future__ import annotations

import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

from helpers.tiny import TINY, fit_into

from simulus.envs.spaces import UnsupportedSpaceError


# ------------------------------------------------------------------ faulty envs
class _Env(gym.Env):
    observation_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = spaces.Discrete(2)
    obs = staticmethod(lambda t: np.zeros(3, np.float32))
    reward = staticmethod(lambda t: 1.0)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.obs(0), {}

    def step(self, action):
        self.t += 1
        return self.obs(self.t), self.reward(self.t), False, self.t >= 20, {}


def _env(name, base=_Env, **attrs):
    cls = type(name, (base,), {k: staticmethod(v) if callable(v) else v for k, v in attrs.items()})
    gym.register(f"bad/{name}-v0", entry_point=cls)
    return f"bad/{name}-v0"


ENVS = {
    "nan_reward": _env("NaNReward", reward=lambda t: float("nan") if t == 5 else 1.0),
    "inf_reward": _env("InfReward", reward=lambda t: float("inf") if t == 3 else 1.0),
    "nan_obs": _env("NaNObs", obs=lambda t: np.array([0, np.nan if t == 4 else 0, 0], np.float32)),
    "wrong_shape_obs": _env("WrongShape", obs=lambda t: np.zeros(3 if t < 2 else 5, np.float32)),
    "object_box": _env("ObjectBox", observation_space=spaces.Box(0, 1, (3,), np.float32)),
    "gray_image": _env("GrayImage", observation_space=spaces.Box(0, 255, (64, 64, 1), np.uint8),
                       obs=lambda t: np.zeros((64, 64, 1), np.uint8)),
    "text_obs": _env("TextObs", observation_space=spaces.Dict(pos=spaces.Box(-1, 1, (2,), np.float32),
                                                              mission=spaces.Text(10)),
                     obs=lambda t: {"pos": np.zeros(2, np.float32), "mission": "go"}),
    "sequence_obs": _env("SequenceObs", observation_space=spaces.Sequence(spaces.Discrete(3))),
    "tuple_actions": _env("TupleActions", action_space=spaces.Tuple((spaces.Discrete(2), spaces.Discrete(3)))),
}
gym.registry[ENVS["object_box"]].entry_point.observation_space.dtype = np.dtype(object)  # Box refuses it itself


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("finished")
    fit_into(root / "run", "--trainer.max_epochs", "1", "--model.schedule.collection_epochs", "1")
    return root / "run"


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


# (case, flags or a callable giving them, exception type, regex the message must match)
CLI_CASES = [
    ("unknown config key", ["--model.no_such_key", "1"], SystemExit, "no_such_key"),
    ("unknown environment id", ["--data.env.id", "NoSuchGame-v9"], ValueError, "unknown environment id 'NoSuchGame-v9'. Use an Atari game"),
    ("segment not longer than the context", ["--model.world_model.segment_blocks", "2"], ValueError,
     r"segment_blocks \(2\) must be larger than model.world_model.context \(2\)"),
    ("imagination horizon 0", ["--model.imagination.horizon", "0"], ValueError, r"horizon \(0\) must be at least 1"),
    ("negative burn-in", ["--model.imagination.burn_in", "-1"], ValueError, r"burn_in \(-1\) must be non-negative"),
    ("context 0", ["--model.world_model.context", "0"], ValueError, r"context \(0\) must be at least 1"),
    ("unknown replay storage", ["--data.replay_storage", "tape"], ValueError, "replay_storage must be 'disk' or 'memory'"),
    ("no collection epoch",
     ["--model.schedule.collection_epochs", "0"], ValueError, "collection_epochs"),
    ("NaN reward", ["--data.env.id", ENVS["nan_reward"]], ValueError,
     r"NaNReward-v0 returned a non-finite reward nan at step 5"),
    ("inf reward", ["--data.env.id", ENVS["inf_reward"]], ValueError, r"non-finite reward inf at step 3"),
    ("NaN observation", ["--data.env.id", ENVS["nan_obs"]], ValueError,
     r"non-finite observation 'vector' at flat index \[1\] \(nan\) at step 4"),
    ("observation of the wrong shape", ["--data.env.id", ENVS["wrong_shape_obs"]], ValueError,
     r"observation 'vector' of shape \(5,\), where its space has \(3,\) at step 2"),
    ("Box of dtype object", ["--data.env.id", ENVS["object_box"]], UnsupportedSpaceError, "observation key 'obs' is a Box of dtype object"),
    ("single-channel image", ["--data.env.id", ENVS["gray_image"]], UnsupportedSpaceError, r"uint8 Box of shape \(64, 64, 1\).*Simulus images are RGB"),
    ("Text observation without a mapping", ["--data.env.id", ENVS["text_obs"]], UnsupportedSpaceError, r"observation key 'mission' has an unsupported space Text.*\{mission: drop\}"),
    ("unsupported observation space", ["--data.env.id", ENVS["sequence_obs"]], UnsupportedSpaceError, "Sequence"),
    ("unsupported action space", ["--data.env.id", ENVS["tuple_actions"]], UnsupportedSpaceError, "Tuple"),
    ("Atari game without NOOP in its minimal action set", ["--data.env.id", "Backgammon"], ValueError,
     "full_action_space"),
    ("unknown DMC task", ["--data.env.id", "walker-fly"], ValueError, "walker-fly"),
    ("pixels for a benchmark maker", ["--data.env.id", "Breakout", "--data.env.pixels", "{size: 64}"], ValueError,
     "apply to generic gymnasium ids"),
]


@pytest.mark.parametrize("case, flags, error, message", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_bad_flags_and_envs_are_named(fit_tiny, capsys, case, flags, error, message):
    with pytest.raises(error) as info:
        fit_tiny("--trainer.max_epochs", "1", "--model.schedule.collection_epochs", "1", *flags)
    text = str(info.value) + capsys.readouterr().err
    import re

    assert re.search(message, text), f"{case}: {text[-1500:]}"


def _not_a_torch_zip(path: Path) -> str:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("hello.txt", "not a checkpoint")
    return str(path)


def _flipped(finished: Path, path: Path) -> str:
    data = bytearray((finished / "checkpoints" / "last.ckpt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return str(path)


RUN_CASES = [
    ("test without a checkpoint", lambda run, tmp: ["test"], ValueError, "evaluates a trained agent: pass --ckpt_path"),
    ("validate without a checkpoint", lambda run, tmp: ["validate"], ValueError, "pass --ckpt_path"),
    ("fit into a directory that holds a run", lambda run, tmp: ["fit", "--trainer.default_root_dir", str(run)],
     ValueError, "already holds a run .* nothing was overwritten"),
    ("missing checkpoint file", lambda run, tmp: ["test", "--ckpt_path", str(tmp / "nope.ckpt")], FileNotFoundError,
     "nope.ckpt does not exist"),
    ("a zip that is not a torch checkpoint", lambda run, tmp: ["test", "--ckpt_path", _not_a_torch_zip(tmp / "z.ckpt")],
     ValueError, "z.ckpt is corrupt or not a PyTorch checkpoint .*not one written by torch.save"),
    ("a text file as checkpoint", lambda run, tmp: ["test", "--ckpt_path", _write(tmp / "t.ckpt", "hello")],
     ValueError, "t.ckpt is corrupt or not a PyTorch checkpoint"),
    ("a bit-flipped checkpoint", lambda run, tmp: ["test", "--ckpt_path", _flipped(run, tmp / "f.ckpt")],
     ValueError, "corrupt"),
    ("checkpoint of another environment",
     lambda run, tmp: ["validate", "--ckpt_path", str(run / "checkpoints" / "last.ckpt"), "--data.env.id",
                       "Acrobot-v1"], ValueError, "written for environment CartPole-v1 .* Acrobot-v1"),
    ("checkpoint of another model size",
     lambda run, tmp: ["validate", "--ckpt_path", str(run / "checkpoints" / "last.ckpt"),
                       "--model.world_model.retnet.d_model", "24"], ValueError, "model of another size"),
    ("YAML syntax error names the file",
     lambda run, tmp: ["fit", "--config", _write(tmp / "broken.yaml", "trainer: {max_epochs: 2\n")], ValueError,
     r"broken.yaml is not valid YAML"),
    ("YAML that is a list names the file",
     lambda run, tmp: ["fit", "--config", _write(tmp / "list.yaml", "- 1\n- 2\n")], ValueError,
     r"list.yaml must be a mapping"),
    ("_base_ naming a missing file",
     lambda run, tmp: ["fit", "--config", _write(tmp / "child.yaml", "_base_: nowhere.yaml\n")], FileNotFoundError,
     r"_base_ names .*nowhere.yaml, which does not exist"),
    ("_base_ loop",
     lambda run, tmp: ["fit", "--config", _write(tmp / "loop.yaml", "_base_: loop.yaml\n")], ValueError,
     "loops back to itself"),
]


@pytest.mark.parametrize("case, args, error, message", RUN_CASES, ids=[c[0] for c in RUN_CASES])
def test_bad_runs_checkpoints_and_configs_are_named(finished, tmp_path, capsys, case, args, error, message):
    argv = args(finished, tmp_path)
    sub, rest = argv[0], argv[1:]
    if "--config" not in rest:
        rest = ["--config", TINY, *rest]
    if "--trainer.default_root_dir" not in rest:
        rest += ["--trainer.default_root_dir", str(tmp_path / "other")]
    from simulus.cli import main

    with pytest.raises(error) as info:
        main([sub, *rest])
    text = str(info.value) + capsys.readouterr().err
    import re

    assert re.search(message, text), f"{case}: {text[-1500:]}"
