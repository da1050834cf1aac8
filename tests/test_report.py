"""Tests of the evaluation report: normalisation, rliable aggregates, inputs, CLI, callback."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from rliable import metrics as rly_metrics

from simulus.evaluation import aggregate as agg
from simulus.evaluation.report import build_report, main, write_report
from simulus.evaluation.results import RESULT_FORMAT, ResultError, load_result, write_result
from simulus.evaluation.rliable_callback import RliableCallback
from simulus.evaluation.scores import (
    CRAFTAX_MAX_REWARD,
    benchmark_tasks,
    canonical_task,
    human_normalized_score,
    list_baselines,
    load_baseline,
    normalize_score,
    resolve_baseline,
)

REPS = 500  # small bootstrap for speed; the CLI default is 50000

# The paper's Atari 100K table (appendix): IQM, median, mean, optimality gap, #superhuman.
PAPER_TABLE = {
    "Simulus": (0.990, 0.982, 1.645, 0.412, 13),
    "dreamerv3": (0.487, 0.485, 1.124, 0.510, 9),
    "REM": (0.673, 0.280, 1.222, 0.482, 12),
}


@pytest.fixture(scope="module")
def paper_report():
    return build_report(benchmark="atari", baselines=list(PAPER_TABLE), reps=REPS, seed=0)


# --------------------------------------------------------------------------- (1) the paper table


def test_published_atari_reproduces_paper_table(paper_report):
    assert list(paper_report.methods) == list(PAPER_TABLE)
    for name, (iqm, median, mean, gap, superhuman) in PAPER_TABLE.items():
        method = paper_report.methods[name]
        est = method.estimates
        assert round(est["iqm"].value, 3) == pytest.approx(iqm, abs=1e-9), name
        assert round(est["median"].value, 3) == pytest.approx(median, abs=1e-9), name
        assert round(est["mean"].value, 3) == pytest.approx(mean, abs=1e-9), name
        assert round(est["optimality_gap"].value, 3) == pytest.approx(gap, abs=1e-9), name
        assert method.superhuman == superhuman, name
        assert method.complete and method.runs_per_task == 5 and len(method.tasks) == 26


def test_paper_per_game_means():
    simulus = load_baseline("atari", "Simulus")
    assert np.mean(simulus.final["Alien"]) == pytest.approx(687.2, abs=0.05)
    assert np.mean(simulus.final["Breakout"]) == pytest.approx(148.9, abs=0.05)


def test_fast_statistic_matches_rliable_metrics():
    rng = np.random.default_rng(0)
    for shape in [(5, 26), (1, 26), (4, 3), (7, 1), (3, 5)]:
        scores = rng.normal(size=shape) * 2
        expected = [
            rly_metrics.aggregate_iqm(scores),
            rly_metrics.aggregate_median(scores),
            rly_metrics.aggregate_mean(scores),
            rly_metrics.aggregate_optimality_gap(scores, gamma=1),
        ]
        assert np.allclose(agg._all_metrics(scores), expected, rtol=0, atol=1e-12), shape


# --------------------------------------------------------------------------- (2) CIs


def test_cis_contain_points_and_are_reproducible(paper_report):
    again = build_report(benchmark="atari", baselines=list(PAPER_TABLE), reps=REPS, seed=0)
    other_seed = build_report(benchmark="atari", baselines=["Simulus"], reps=REPS, seed=1)
    for name, method in paper_report.methods.items():
        for metric, est in method.estimates.items():
            assert est.low <= est.value <= est.high, (name, metric)
            assert est.low < est.high, (name, metric)
            same = again.methods[name].estimates[metric]
            assert (same.low, same.high) == (est.low, est.high), (name, metric)
    assert other_seed.methods["Simulus"].estimates["iqm"].low != paper_report.methods["Simulus"].estimates["iqm"].low


def test_bootstrap_leaves_global_rng_alone():
    np.random.seed(123)
    expected = np.random.rand()
    np.random.seed(123)
    agg.interval_estimates({"a": np.random.RandomState(0).rand(3, 4)}, reps=50, seed=7)
    assert np.random.rand() == expected


def test_method_ci_independent_of_other_methods(paper_report):
    alone = build_report(benchmark="atari", baselines=["REM"], reps=REPS, seed=0)
    assert alone.methods["REM"].estimates["iqm"] == paper_report.methods["REM"].estimates["iqm"]


# --------------------------------------------------------------------------- (3) normalisation


def test_human_normalisation_including_below_random():
    # Breakout: random 1.7, human 30.5.
    assert human_normalized_score("Breakout", 1.7) == pytest.approx(0.0)
    assert human_normalized_score("Breakout", 30.5) == pytest.approx(1.0)
    assert human_normalized_score("Breakout", 59.3) == pytest.approx(2.0)
    assert human_normalized_score("Breakout", 0.0) == pytest.approx(-1.7 / 28.8)
    # Pong: random -20.7, human 14.6; -21 is below random play.
    assert human_normalized_score("Pong", -21.0) == pytest.approx(-0.3 / 35.3)
    assert human_normalized_score("Pong", -21.0) < 0
    values = human_normalized_score("Pong", [-20.7, 14.6])
    assert np.allclose(values, [0.0, 1.0])
    with pytest.raises(KeyError):
        human_normalized_score("NotAGame", 1.0)


def test_other_normalisations():
    assert normalize_score("dmc", "walker-walk", 950.0) == pytest.approx(0.95)
    assert normalize_score("craftax", "Craftax-Symbolic-v1", 22.6) == pytest.approx(22.6 / CRAFTAX_MAX_REWARD)
    assert normalize_score("gym", "CartPole-v1", 500.0) == 500.0
    assert normalize_score("atari", "Pong", -20.7) == pytest.approx(0.0)


def test_task_names_and_baselines():
    assert len(benchmark_tasks("atari")) == 26 and len(benchmark_tasks("dmc")) == 18
    assert canonical_task("atari", "ALE/MsPacman-v5") == "MsPacman"
    assert canonical_task("atari", "BreakoutNoFrameskip-v4") == "Breakout"
    assert canonical_task("dmc", "walker_walk") == "walker-walk"
    assert canonical_task("atari", "Tetris") is None
    assert resolve_baseline("atari", "DreamerV3") == "dreamerv3"
    assert resolve_baseline("atari", "simulus") == "Simulus"
    assert "HUMAN" not in list_baselines("atari") and "RANDOM" not in list_baselines("atari")
    assert {"Simulus", "PPO_RNN"} <= set(list_baselines("craftax"))
    with pytest.raises(KeyError, match="available"):
        resolve_baseline("atari", "nope")
    assert set(load_baseline("atari", "Simulus-A").final) == {"Breakout"}


def test_published_dmc_and_craftax_reports(tmp_path):
    dmc = build_report(benchmark="dmc", baselines=["Simulus"], reps=100)
    assert dmc.methods["Simulus"].complete and 0 < dmc.methods["Simulus"].estimates["iqm"].value < 1
    craftax = build_report(benchmark="craftax", baselines=["Simulus", "PPO_RNN"], reps=100)
    assert craftax.curves["Simulus"].env_steps[-1] == 1_000_000
    assert craftax.methods["Simulus"].estimates["mean"].value > craftax.methods["PPO_RNN"].estimates["mean"].value
    written = write_report(craftax, tmp_path)
    assert written["sample_efficiency"].stat().st_size > 0
    import stat

    for name in ("report.md", "report.json"):  # readable by others (not mkstemp's 0600), under umask 022
        mode = stat.S_IMODE((tmp_path / name).stat().st_mode)
        assert mode & 0o044 == 0o044 or os.umask(os.umask(0)) & 0o044, (name, oct(mode))


# --------------------------------------------------------------------------- (4) inputs


def _result(path: Path, env_id: str, seed: int, score: float, variant: str | None = None, curve: bool = True) -> Path:
    fields = dict(
        benchmark="atari",
        env_id=env_id,
        seed=seed,
        env_steps=100_000,
        final_returns=[score - 1.0, score + 1.0],
        wall_time_s=1.0,
        config={"lr": 1e-4},
    )
    if variant is not None:
        fields["variant"] = variant
    if curve:
        fields["eval_curve"] = [
            {"epoch": e, "env_steps": e * 200, "mean_return": score * e / 600, "returns": [score * e / 600]}
            for e in (200, 400, 600)
        ]
    return write_result(path / "results.json", **fields)


@pytest.fixture()
def messy_runs(tmp_path):
    root = tmp_path / "runs"
    # Breakout 3 seeds, Pong 2 seeds (unequal), nothing else (missing games).
    for seed, score in enumerate([20.0, 30.0, 40.0]):
        _result(root / f"breakout_{seed}" / "lightning_logs" / "version_0", "Breakout", seed, score)
    for seed, score in enumerate([-21.0, 10.0]):  # seed 0 is below random
        _result(root / f"pong_{seed}", "ALE/Pong-v5", seed, score)
    _result(root / "ablation", "Breakout", 0, 5.0, variant="no intrinsic", curve=False)
    bad = root / "broken" / "results.json"
    bad.parent.mkdir(parents=True)
    bad.write_text('{"format": "simulus-result/1", "benchmark": "atari", "env_')  # truncated
    foreign = root / "other" / "results.json"
    foreign.parent.mkdir(parents=True)
    foreign.write_text(json.dumps({"format": "someone-else/2", "score": 3}))
    return root, bad, foreign


def test_report_on_messy_inputs(messy_runs, tmp_path):
    root, bad, foreign = messy_runs
    report = build_report([root], benchmark="atari", baselines=["Simulus"], reps=REPS)
    out = tmp_path / "out"
    written = write_report(report, out)
    data = json.loads((out / "report.json").read_text())
    text = (out / "report.md").read_text()

    joined = "\n".join(data["warnings"])
    assert str(bad) in joined and "truncated" in joined
    assert str(foreign) in joined and "someone-else/2" in joined
    assert "unequal seed counts" in joined and "Breakout seeds [2]" in joined
    assert "24 of 26 atari tasks missing" in joined
    assert str(bad) in text and str(foreign) in text
    assert sorted(data["inputs"]["skipped"]) == sorted([str(bad.resolve()), str(foreign.resolve())])

    ours = data["methods"]["Simulus (this repo)"]
    assert ours["kind"] == "runs" and not ours["complete"] and ours["n_tasks"] == 2
    assert ours["runs_per_task"] == 2 and ours["dropped_seeds"] == {"Breakout": [2]}
    assert ours["per_task"]["Breakout"]["n_seeds"] == 3  # the table keeps every seed
    assert ours["per_task"]["Pong"]["raw_mean"] == pytest.approx(-5.5)
    # Aggregates over the rectangular matrix: Breakout seeds 0, 1 and Pong seeds 0, 1.
    expected = np.array(
        [
            [human_normalized_score("Breakout", 20.0), human_normalized_score("Pong", -21.0)],
            [human_normalized_score("Breakout", 30.0), human_normalized_score("Pong", 10.0)],
        ]
    )
    assert ours["iqm"] == pytest.approx(rly_metrics.aggregate_iqm(expected))
    assert ours["mean"] == pytest.approx(rly_metrics.aggregate_mean(expected))
    assert ours["superhuman"] == 0
    assert data["methods"]["no intrinsic"]["n_tasks"] == 1
    assert data["methods"]["Simulus"]["complete"]
    assert "Simulus (this repo)" in data["curves"] and "no intrinsic" not in data["curves"]
    assert data["curves"]["Simulus (this repo)"]["env_steps"] == [40_000, 80_000, 120_000]
    assert {"aggregates", "performance_profile", "sample_efficiency"} <= set(written)
    assert all(p.stat().st_size > 0 for p in written.values())


def test_duplicate_and_foreign_benchmark(tmp_path):
    _result(tmp_path / "a", "Breakout", 0, 10.0)
    _result(tmp_path / "b", "Breakout", 0, 12.0)  # same variant/game/seed, written later
    write_result(tmp_path / "c" / "results.json", benchmark="dmc", env_id="walker-walk", seed=0, final_returns=[500.0])
    report = build_report([tmp_path], benchmark="atari", reps=50)
    joined = "\n".join(report.warnings)
    assert "duplicate result" in joined and "benchmark 'dmc'" in joined
    assert report.methods["Simulus (this repo)"].per_task["Breakout"].raw_mean == pytest.approx(12.0)


def test_result_schema_validation(tmp_path):
    path = write_result(tmp_path, benchmark="atari", env_id="Pong", seed=1, final_returns=[1.0, 3.0])
    result = load_result(path)
    assert result["format"] == RESULT_FORMAT and result["final_mean_return"] == 2.0
    assert result["variant"] == "Simulus (this repo)" and result["version"]
    assert write_result(tmp_path / "new_run", benchmark="gym", env_id="CartPole-v1", seed=0, final_mean_return=9.0) == (
        tmp_path / "new_run" / "results.json"
    )
    with pytest.raises(ResultError, match="seed"):
        write_result(tmp_path / "x.json", benchmark="atari", env_id="Pong", seed="one", final_returns=[1.0])
    with pytest.raises(ResultError, match="finite"):
        write_result(tmp_path / "x.json", benchmark="atari", env_id="Pong", seed=0, final_returns=[math.nan])
    with pytest.raises(ResultError, match="final_mean_return"):
        write_result(tmp_path / "x.json", benchmark="atari", env_id="Pong", seed=0)
    assert not (tmp_path / "x.json").exists()
    (tmp_path / "list.json").write_text("[1, 2]")
    with pytest.raises(ResultError, match="list.json"):
        load_result(tmp_path / "list.json")


# --------------------------------------------------------------------------- (5) CLI


def test_cli_on_published_data(tmp_path, capsys):
    out = tmp_path / "paper"
    argv = ["--benchmark", "atari", "--baselines", "Simulus", "dreamerv3", "REM", "--reps", str(REPS), "--out", str(out)]
    assert main(argv) == 0
    data = json.loads((out / "report.json").read_text())
    assert set(data["methods"]) == {"Simulus", "dreamerv3", "REM"}
    for name, entry in data["methods"].items():
        for metric in ("iqm", "median", "mean", "optimality_gap"):
            assert isinstance(entry[metric], float)
            low, high = entry[f"{metric}_ci"]
            assert low <= entry[metric] <= high
        assert round(entry["iqm"], 3) == PAPER_TABLE[name][0]
    assert (out / "report.md").exists() and (out / "performance_profile.png").exists()
    assert "Simulus: IQM 0.990" in capsys.readouterr().out


def test_cli_errors(tmp_path, capsys):
    assert main([str(tmp_path / "empty"), "--no-figures"]) == 1
    assert "pass --benchmark" in capsys.readouterr().err


# --------------------------------------------------------------------------- (6) callback


class _RecordingLogger:
    def __init__(self):
        self.logged: list[tuple[dict, int]] = []

    def log_metrics(self, metrics, step):
        self.logged.append((dict(metrics), step))

    def save(self):
        pass


def test_callback_refresh_writes_report(messy_runs):
    root, _, _ = messy_runs
    fake_logger = _RecordingLogger()
    trainer = SimpleNamespace(
        log_dir=str(root / "breakout_0" / "lightning_logs"),
        default_root_dir=str(root),
        is_global_zero=True,
        loggers=[fake_logger],
        global_step=42,
        sanity_checking=False,
    )
    callback = RliableCallback(benchmark="atari")
    assert callback.resolve_runs_root(trainer) == (root / "breakout_0").resolve()

    callback = RliableCallback(runs_root=str(root), benchmark="atari", figures=False)
    report = callback.refresh(trainer, None)
    assert report is not None
    data = json.loads((root / "report" / "report.json").read_text())
    assert data["settings"]["reps"] == 2000
    assert set(data["methods"]) == {"Simulus (this repo)", "no intrinsic"}
    (metrics, step), = fake_logger.logged
    assert step == 42
    assert metrics["rliable/Simulus_this_repo/iqm"] == pytest.approx(data["methods"]["Simulus (this repo)"]["iqm"])
    assert "rliable/no_intrinsic/optimality_gap_ci_high" in metrics and "rliable/iqm" not in metrics

    trainer.is_global_zero = False
    assert callback.refresh(trainer, None) is None


def test_callback_with_lightning_trainer(tmp_path):
    from lightning.pytorch import Callback, Trainer
    from lightning.pytorch.demos.boring_classes import BoringModel
    from lightning.pytorch.loggers import CSVLogger

    class WriteResult(Callback):  # stands for the trainer's result writer
        def on_fit_end(self, trainer, pl_module):
            _result(Path(trainer.log_dir), "Pong", 0, 15.0)

    runs = tmp_path / "runs"
    _result(runs / "exp" / "earlier_run", "Pong", 1, 12.0)
    logger = CSVLogger(save_dir=str(runs), name="exp")
    trainer = Trainer(
        max_epochs=1,
        limit_train_batches=2,
        limit_val_batches=1,
        logger=logger,
        callbacks=[WriteResult(), RliableCallback(benchmark="atari", reps=200, every_eval=True)],
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        log_every_n_steps=1,
    )
    trainer.fit(BoringModel())
    data = json.loads((runs / "exp" / "report" / "report.json").read_text())
    assert data["methods"]["Simulus (this repo)"]["per_task"]["Pong"]["n_seeds"] == 2
    logged = (Path(logger.log_dir) / "metrics.csv").read_text()
    assert "rliable/iqm" in logged


# --------------------------------------------------------------------------- notebook


def test_notebook_is_valid_nbformat4():
    path = Path(__file__).resolve().parents[1] / "notebooks" / "report.ipynb"
    notebook = json.loads(path.read_text())
    assert notebook["nbformat"] == 4
    code_cells = [c for c in notebook["cells"] if c["cell_type"] == "code"]
    assert code_cells
    for cell in code_cells:
        assert cell["outputs"] == [] and "id" in cell
        compile("".join(cell["source"]), str(path), "exec")
    assert any("build_report" in "".join(c["source"]) for c in code_cells)
