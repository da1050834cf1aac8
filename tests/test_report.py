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
    # Every Craftax score is below 0.08 of the maximum: the profile's thresholds end just past the highest.
    highest = max(np.max(normalize_score("craftax", "Craftax-Symbolic-v1", v)) for m in ("Simulus", "PPO_RNN")
                  for v in load_baseline("craftax", m).final.values())
    assert highest < 0.08 and highest < craftax.taus[-1] < 1.05 * highest and craftax.taus[0] == 0
    written = write_report(craftax, tmp_path)
    assert written["sample_efficiency"].stat().st_size > 0
    import stat

    umask = os.umask(0)
    os.umask(umask)
    for path in [tmp_path / "report.md", tmp_path / "report.json", *tmp_path.glob("*.png")]:
        mode = stat.S_IMODE(path.stat().st_mode)  # what open(..., "w") gives, not mkstemp's 0600
        assert mode == 0o666 & ~umask, (path.name, oct(mode))
    assert len(list(tmp_path.glob("*.png"))) == 4 and not list(tmp_path.glob(".*tmp"))


def test_dreamerv3_dmc_baseline_and_curves_are_packaged():
    assert list_baselines("dmc") == ["dreamerv3", "Simulus"]  # the curves file is no method of its own
    dreamer = load_baseline("dmc", "dreamerv3")
    assert set(dreamer.final) == set(benchmark_tasks("dmc")) and all(len(v) == 5 for v in dreamer.final.values())
    for task, curves in dreamer.curves.items():
        assert len(curves) == 5
        for final, curve in zip(dreamer.final[task], curves):
            assert curve.env_steps[0] == 10_000 and curve.env_steps[-1] == 490_000 and curve.env_steps.size == 49
            assert curve.returns[-1] == pytest.approx(final)  # the final score is the curve's last point
    report = build_report(benchmark="dmc", baselines=["Simulus", "dreamerv3"], reps=200)
    assert list(report.curves) == ["dreamerv3"] and report.curves["dreamerv3"].tasks == list(benchmark_tasks("dmc"))
    assert report.curves["dreamerv3"].runs_per_task == 5 and report.curves["dreamerv3"].env_steps.size == 49
    shipped = Path(__file__).resolve().parents[1] / "src" / "simulus" / "evaluation" / "baselines"
    published = Path(__file__).resolve().parents[2] / "shared" / "data" / "baselines" / "dmc"
    for name in ("dreamerv3.json", "dreamerv3_curves.json"):
        if published.is_dir():
            assert (shipped / "dmc" / name).read_bytes() == (published / name).read_bytes(), name
    for path in shipped.rglob("*.json"):  # package data with normal permissions
        assert path.stat().st_mode & 0o777 == 0o644, (path, oct(path.stat().st_mode))


# --------------------------------------------------------------------------- probability of improvement


def test_probability_of_improvement_matches_rliable():
    rng = np.random.default_rng(1)
    cases = [
        (rng.normal(size=(5, 4)), rng.normal(size=(5, 4))),
        (rng.normal(size=(3, 2)), rng.normal(size=(7, 2))),  # unequal run counts
        (np.array([[1.0, 2.0], [1.0, 3.0]]), np.array([[1.0, 2.0], [0.0, 3.0], [1.0, 5.0]])),  # ties
        (np.array([[0.5, 1.0]]), np.array([[0.5, 1.0]])),  # identical: 0.5
    ]
    for x, y in cases:
        assert agg.probability_of_improvement(x, y) == pytest.approx(
            rly_metrics.probability_of_improvement(x, y), abs=1e-12
        )
    with pytest.raises(ValueError, match="same tasks"):
        agg.probability_of_improvement(np.zeros((2, 3)), np.zeros((2, 4)))
    # The CI is rliable's: its bootstrap of pairs with rliable's own statistic gives the same interval.
    from rliable import library as rly

    x, y = cases[1]
    with agg.seeded_numpy_rng(3):
        _, ci = rly.get_interval_estimates(
            {"p": [x, y]}, lambda a, b: np.array([rly_metrics.probability_of_improvement(a, b)]), reps=40
        )
    est = agg.improvement_estimates({("x", "y"): (x, y)}, reps=40, seed=3)[("x", "y")]
    assert (est.low, est.high) == pytest.approx(tuple(np.ravel(ci["p"])), abs=1e-12)


def test_probability_of_improvement_on_the_paper_scores(tmp_path):
    report = build_report(benchmark="atari", baselines=["Simulus", "REM"], reps=2000, seed=0)
    (imp,) = report.improvements
    assert (imp.x, imp.y) == ("Simulus", "REM") and len(imp.tasks) == 26 and (imp.runs_x, imp.runs_y) == (5, 5)
    # rliable's value for these scores: P(Simulus > REM) = 0.695 [0.642, 0.752] (2000 replications, seed 0).
    est = imp.estimate
    assert (round(est.value, 3), round(est.low, 3), round(est.high, 3)) == (0.695, 0.642, 0.752)
    write_report(report, tmp_path, figures=False)
    text = (tmp_path / "report.md").read_text()
    assert "| Simulus | REM | 0.695 [0.642, 0.752] | 26 (the shared set) | 5, 5 |" in text
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["probability_of_improvement"][0]["ci"] == [pytest.approx(est.low), pytest.approx(est.high)]


# --------------------------------------------------------------------------- shared task set


def _dmc_run(root: Path, task: str, seed: int, score: float) -> Path:
    curve = [{"epoch": e, "env_steps": e * 1000, "mean_return": score * e / 500} for e in (100, 200, 300, 400)]
    return write_result(root / task / f"seed_{seed}", benchmark="dmc", env_id=task, seed=seed, env_steps=500_000,
                        final_returns=[score], eval_curve=curve)


def test_one_task_run_is_compared_on_its_task(tmp_path):
    for seed, score in enumerate([600.0, 700.0, 650.0]):
        _dmc_run(tmp_path / "runs", "walker-run", seed, score)
    report = build_report([tmp_path / "runs"], benchmark="dmc", baselines=["Simulus", "dreamerv3"], reps=300)
    assert report.shared_tasks == ["walker-run"] and report.shared_rule == "the tasks of the runs"
    for name in ("Simulus", "dreamerv3"):
        method = report.methods[name]
        walker = normalize_score("dmc", "walker-run", load_baseline("dmc", name).final["walker-run"])
        assert method.tasks == ["walker-run"] and method.runs_per_task == 5
        assert method.estimates["mean"].value == pytest.approx(np.mean(walker))  # not the 18-task mean
        assert method.own is not None and len(method.own.tasks) == 18
        assert method.own.estimates["mean"].value != pytest.approx(method.estimates["mean"].value)
    ours = report.methods["Simulus (this repo)"]
    assert ours.own is None and ours.runs_per_task == 3
    assert [(i.x, i.y, i.tasks) for i in report.improvements] == [
        ("Simulus (this repo)", "Simulus", ["walker-run"]),
        ("Simulus (this repo)", "dreamerv3", ["walker-run"]),
    ]
    # The profile and the curves are on walker-run too; the curves end with each run's final evaluation.
    assert report.profiles["Simulus"].size == report.taus.size
    assert set(report.curves) == {"Simulus (this repo)", "dreamerv3"}
    assert report.curves["dreamerv3"].tasks == ["walker-run"]
    assert report.curves["Simulus (this repo)"].env_steps.tolist() == [100_000, 200_000, 300_000, 400_000, 500_000]
    assert report.curves["Simulus (this repo)"].iqm[-1] == pytest.approx(0.65)
    text = report.to_markdown()
    assert "**Shared task set: 1 task** (the tasks of the runs): walker-run." in text
    assert "## Aggregates on each method's own tasks" in text and "| Simulus | published | 18/18 | 5 |" in text


def test_method_without_a_shared_task_is_left_out(tmp_path):
    _result(tmp_path, "Pong", 0, 5.0)
    report = build_report([tmp_path], benchmark="atari", baselines=["Simulus-A", "REM"], reps=100)
    assert list(report.methods) == ["Simulus (this repo)", "REM"]
    assert any("Simulus-A: none of its tasks (Breakout) is in the shared task set (Pong); left out" in w
               for w in report.warnings)


def test_baselines_alone_use_the_benchmark_and_flag_partial_ones():
    report = build_report(benchmark="atari", baselines=["Simulus", "Simulus-A"], reps=100)
    assert report.shared_tasks == list(benchmark_tasks("atari"))
    partial = report.methods["Simulus-A"]
    assert partial.tasks == ["Breakout"] and len(partial.shared_missing) == 25 and partial.own is None
    assert "| Simulus-A | published | 1/26 (partial) |" in report.to_markdown()


# --------------------------------------------------------------------------- gym


def test_gym_reports_no_optimality_gap(tmp_path):
    for seed, score in enumerate([200.0, 500.0, 350.0]):
        write_result(tmp_path / f"s{seed}", benchmark="gym", env_id="CartPole-v1", seed=seed, final_returns=[score])
    report = build_report([tmp_path], reps=100)
    assert report.benchmark == "gym" and report.metrics == ("iqm", "median", "mean")
    est = report.methods["Simulus (this repo)"].estimates
    assert math.isnan(est["optimality_gap"].value) and est["mean"].value == pytest.approx(350.0)
    out = tmp_path / "report"
    write_report(report, out)
    data = json.loads((out / "report.json").read_text())
    ours = data["methods"]["Simulus (this repo)"]
    assert ours["optimality_gap"] is None and ours["optimality_gap_ci"] == [None, None]
    text = (out / "report.md").read_text()
    assert "Optimality gap" not in text.split("## Aggregates")[1].split("## Per-task")[0]
    fig = agg.figure_interval_estimates(
        {"a": est}, metrics=report.metrics
    )
    assert [ax.get_title() for ax in fig.axes] == ["IQM", "Median", "Mean"]


# --------------------------------------------------------------------------- figures


def _inside(limits, values):
    low, high = limits
    margin = 0.01 * (high - low)
    return all(low + margin < v < high - margin for v in values)


def test_figures_are_sized_to_their_content():
    one = {"Simulus": {m: agg.Estimate(0.88, 0.867, 0.89) for m in agg.METRICS}}
    fig = agg.figure_interval_estimates(one)
    for ax in fig.axes:
        low, high = ax.get_xlim()
        assert (0.89 - 0.867) / (high - low) < 0.6  # a lone interval does not fill its panel
        assert _inside((low, high), [0.867, 0.88, 0.89])
    # A zero-width interval on 0 (a markers-on-the-edge case) and a wide one: every end and point inside.
    many = {
        "a": {m: agg.Estimate(0.0, 0.0, 0.0) for m in agg.METRICS},
        "b": {m: agg.Estimate(2.0, 1.0, 3.0) for m in agg.METRICS},
    }
    fig = agg.figure_interval_estimates(many)
    for ax in fig.axes:
        assert _inside(ax.get_xlim(), [0.0, 1.0, 2.0, 3.0])
        low, high = ax.get_ylim()
        assert _inside((high, low), [0, 1])  # rows (the y axis runs downwards)
        assert len(ax.lines) == 2  # a visible marker per method, even for the zero-width interval
    taus = np.linspace(0, 0.08, 11)
    profile = {"a": np.linspace(1, 0, 11)}
    fig = agg.figure_performance_profiles(taus, profile, {"a": np.stack([profile["a"], profile["a"]])})
    (ax,) = fig.axes
    assert _inside(ax.get_ylim(), [0.0, 1.0]) and ax.get_xlim()[1] < 0.1
    curve = agg.CurveEstimate(np.array([1e4, 2e4, 5e5]), np.array([0.0, 0.5, 1.0]), np.array([0.0, 0.4, 0.9]),
                              np.array([0.1, 0.6, 1.0]), runs_per_task=2, tasks=["a"])
    (ax,) = agg.figure_sample_efficiency({"m": curve}).axes
    assert _inside(ax.get_xlim(), [1e4, 5e5]) and _inside(ax.get_ylim(), [0.0, 1.0])
    assert ax.lines[0].get_marker() == "o"
    (ax,) = agg.figure_probability_of_improvement({("x", "y"): agg.Estimate(1.0, 1.0, 1.0)}).axes
    assert _inside(ax.get_xlim(), [0.5, 1.0])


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

    # The shared task set is what every run variant has: "no intrinsic" ran Breakout only.
    assert data["shared_tasks"]["tasks"] == ["Breakout"]
    assert "**Shared task set: 1 task** (the tasks every run variant has): Breakout." in text
    assert "compared on the 1 shared task (Breakout)" in joined

    ours = data["methods"]["Simulus (this repo)"]
    assert ours["kind"] == "runs" and not ours["complete"] and ours["n_tasks"] == 1
    assert ours["runs_per_task"] == 3 and ours["dropped_seeds"] == {}  # Breakout alone: all 3 seeds
    breakout = np.array([[human_normalized_score("Breakout", v)] for v in (20.0, 30.0, 40.0)])
    assert ours["iqm"] == pytest.approx(rly_metrics.aggregate_iqm(breakout))
    assert ours["per_task"]["Breakout"]["n_seeds"] == 3  # the table keeps every seed
    assert ours["per_task"]["Pong"]["raw_mean"] == pytest.approx(-5.5)
    # Over its own two tasks, the rectangular matrix: Breakout seeds 0, 1 and Pong seeds 0, 1.
    own = ours["own_tasks"]
    assert own["n_tasks"] == 2 and own["runs_per_task"] == 2 and own["dropped_seeds"] == {"Breakout": [2]}
    expected = np.array(
        [
            [human_normalized_score("Breakout", 20.0), human_normalized_score("Pong", -21.0)],
            [human_normalized_score("Breakout", 30.0), human_normalized_score("Pong", 10.0)],
        ]
    )
    assert own["iqm"] == pytest.approx(rly_metrics.aggregate_iqm(expected))
    assert own["mean"] == pytest.approx(rly_metrics.aggregate_mean(expected))
    assert own["superhuman"] == 0 and ours["superhuman"] == 0
    assert data["methods"]["no intrinsic"]["n_tasks"] == 1 and data["methods"]["no intrinsic"]["own_tasks"] is None
    published = data["methods"]["Simulus"]
    assert published["complete"] and published["tasks"] == ["Breakout"] and published["own_tasks"]["n_tasks"] == 26
    simulus_breakout = np.array(load_baseline("atari", "Simulus").final["Breakout"])[:, None]
    assert published["mean"] == pytest.approx(human_normalized_score("Breakout", simulus_breakout).mean())
    # P(X > Y): every run variant against every other method, on the tasks each pair shares.
    pairs = {(p["x"], p["y"]): p for p in data["probability_of_improvement"]}
    assert set(pairs) == {
        ("Simulus (this repo)", "no intrinsic"),
        ("Simulus (this repo)", "Simulus"),
        ("no intrinsic", "Simulus"),
    }
    assert pairs[("Simulus (this repo)", "Simulus")]["tasks"] == ["Breakout", "Pong"]
    assert pairs[("Simulus (this repo)", "Simulus")]["runs_per_task"] == [2, 5]
    assert pairs[("Simulus (this repo)", "no intrinsic")]["probability"] == pytest.approx(1.0)  # 20, 30, 40 > 5
    assert "| Simulus (this repo) | no intrinsic | 1.000 [1.000, 1.000] | 1 (the shared set) | 3, 1 |" in text
    assert "Simulus (this repo)" in data["curves"] and "no intrinsic" not in data["curves"]
    assert data["curves"]["Simulus (this repo)"]["env_steps"] == [40_000, 80_000, 120_000]
    assert {"aggregates", "performance_profile", "probability_of_improvement", "sample_efficiency"} <= set(written)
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
