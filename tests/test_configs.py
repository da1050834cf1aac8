"""The shipped benchmark configs: they parse, and their networks have the
authors' sizes (SPEC 10; the issue's DMC / Craftax figures)."""

from pathlib import Path

import pytest

from simulus.cli import SimulusCLI
from simulus.data.datamodule import ReplayDataModule
from simulus.spec import ActionSpec, ModalitySpec, ObsSpec

ROOT = Path(__file__).resolve().parents[1]

CRAFTAX_OBS = ObsSpec((ModalitySpec("vector", (47,)), ModalitySpec("categorical", (1,), (4,)),
                       ModalitySpec("grid", (9, 11), (37, 5, 40, 20))))
ATARI_OBS = ObsSpec((ModalitySpec("image", (64, 64, 3)),))


DMC_OBS = ObsSpec((ModalitySpec("vector", (24,)),))
SPECS = {"atari.yaml": (ATARI_OBS, ActionSpec("discrete", 6)), "dmc.yaml": (DMC_OBS, ActionSpec("continuous", 6)),
         "craftax.yaml": (CRAFTAX_OBS, ActionSpec("discrete", 43)),
         "quickstart.yaml": (ObsSpec((ModalitySpec("vector", (4,)),)), ActionSpec("discrete", 2))}
SPECS["tiny.yaml"] = SPECS["quickstart.yaml"]
NO_LPIPS = ["--model.tokenizer.image.perceptual_weight", "0"]  # the LPIPS weights may be absent here


@pytest.fixture(autouse=True)
def _specs(monkeypatch):
    """A config's agent is built for the specs the test names (``SPECS`` by default),
    without making the config's environment (Craftax and DMC take seconds to build)."""
    chosen, real = {}, ReplayDataModule.env_specs

    def env_specs(dm):
        if "config" not in chosen:  # a test that trains: the real environment
            return real(dm)
        return chosen.get("specs") or SPECS[chosen["config"]]

    monkeypatch.setattr(ReplayDataModule, "env_specs", env_specs)
    return chosen


def _cli(config, *extra, specs=None, chosen=None):
    chosen.update(config=config, specs=specs)
    return SimulusCLI(args=["--config", str(ROOT / "configs" / config), *(NO_LPIPS if config == "atari.yaml" else []),
                            *extra], run=False)


def _agent(config, *extra, specs=None, chosen=None):
    return _cli(config, *extra, specs=specs, chosen=chosen).model


def _count(module):
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


@pytest.mark.parametrize("config,obs,action,wm,ctrl", [
    ("dmc.yaml", ObsSpec((ModalitySpec("vector", (24,)),)), ActionSpec("continuous", 6), 5_686_068, 2_559_027),
    ("craftax.yaml", CRAFTAX_OBS, ActionSpec("discrete", 43), 7_232_006, 5_784_364),
])
def test_parameter_counts_within_5_percent(config, obs, action, wm, ctrl, _specs):
    agent = _agent(config, specs=(obs, action), chosen=_specs)
    assert _count(agent.world_model.net) == pytest.approx(wm, rel=0.05)
    assert _count(agent.controller.net) == pytest.approx(ctrl, rel=0.05)


def test_spec10_atari_parameter_counts_within_3_percent(_specs):
    agent = _agent("atari.yaml", chosen=_specs)
    assert _count(agent.tokenizer.net) == pytest.approx(5_596_931, rel=0.03)
    assert _count(agent.world_model.net) == pytest.approx(10_814_595, rel=0.03)
    assert _count(agent.controller.net) == pytest.approx(4_641_095, rel=0.03)
    assert agent.tokenizer.net.tokens_per_obs == 64


@pytest.mark.parametrize("config", ["quickstart.yaml", "tiny.yaml", "atari.yaml", "dmc.yaml", "craftax.yaml"])
def test_configs_schedules_are_consistent(config, _specs):
    cli = _cli(config, chosen=_specs)
    cli.model.schedule.validate(cli.trainer.max_epochs)


def test_paper_schedules(_specs):
    atari = _agent("atari.yaml", chosen=_specs).schedule
    assert atari.total_env_steps == 100_000
    assert [atari.plan(e).phases for e in (4, 5, 25, 50)] == [
        (), (("tokenizer", 200, 128),), (("tokenizer", 200, 128), ("world_model", 200, 32)),
        (("tokenizer", 200, 128), ("world_model", 200, 32), ("controller", 80, 128))]
    assert atari.plan(499).collect_steps == 200 and atari.plan(500).collect_steps == 0
    dmc = _agent("dmc.yaml", chosen=_specs).schedule
    assert dmc.total_env_steps == 500_000
    assert dmc.plan(20, tokenizer_trainable=False).critic_only and not dmc.plan(25, tokenizer_trainable=False).critic_only
    assert _agent("craftax.yaml", chosen=_specs).schedule.total_env_steps == 1_000_000


@pytest.mark.parametrize("ablation,check", [
    ("no_intrinsic.yaml", lambda a, d: a.imagination.intrinsic is False),
    ("no_prioritized.yaml", lambda a, d: d.priority.enabled is False),
    ("no_rac.yaml", lambda a, d: not a.world_model_cfg.reward.classification and not a.controller_cfg.critic.classification),
])
def test_ablation_configs_override_a_benchmark_config(ablation, check, _specs):
    cli = _cli("atari.yaml", "--config", str(ROOT / "configs" / "ablations" / ablation), chosen=_specs)
    assert check(cli.model, cli.datamodule)
    assert cli.model.variant.startswith("Simulus (no")
    # everything else is the benchmark's
    assert cli.model.world_model_cfg.retnet.num_layers == 10 and cli.model.schedule.collection_epochs == 500


def test_no_rac_ablation_trains(tmp_path):
    from simulus.nn.hl_gauss import SymlogMSE

    cli = SimulusCLI(args=["fit", "--config", str(ROOT / "configs" / "tiny.yaml"), "--config",
                           str(ROOT / "configs" / "ablations" / "no_rac.yaml"), "--trainer.default_root_dir", str(tmp_path)])
    assert isinstance(cli.model.world_model.net.regression, SymlogMSE)
    assert isinstance(cli.model.controller.net.value_fn, SymlogMSE)
    import json
    assert json.loads((tmp_path / "results.json").read_text())["variant"] == "Simulus (no RaC)"
