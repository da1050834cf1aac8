"""Tests of the benchmark registry (simulus.benchmarks): the records, env-id recognition,
and that a new record is all it takes for results, scores, the report and the env maker."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest

from simulus import benchmarks
from simulus.benchmarks import BENCHMARKS, FALLBACK, Benchmark, benchmark, benchmark_of, env_kind, resolve


def test_records_in_order_with_their_fields():
    assert list(BENCHMARKS) == ["atari", "dmc", "craftax", "gym"]
    assert all(name == b.name for name, b in BENCHMARKS.items())
    atari, dmc, craftax, gym = BENCHMARKS.values()
    assert [b.title for b in BENCHMARKS.values()] == ["Atari 100K", "DMC proprioception 500K", "Craftax-1M", "gym"]
    assert [b.normalization for b in BENCHMARKS.values()] == [
        "human-normalised score (score - random) / (human - random)",
        "return / 1000",
        "return / 226 (fraction of the maximum reward; x100 = % of max)",
        "raw return (not normalised)",
    ]
    assert [b.score_label for b in BENCHMARKS.values()] == [
        "human-normalised score", "return / 1000", "return / 226 (fraction of max)", "raw return"]
    assert atari.normaliser == "simulus.evaluation.scores:human_normalized_score"
    assert (dmc.normaliser, craftax.normaliser, gym.normaliser) == (1000.0, 226.0, None)
    assert [b.normalised for b in BENCHMARKS.values()] == [True, True, True, False]
    assert (atari.tasks_file, dmc.tasks_file, craftax.tasks, gym.tasks, gym.tasks_file) == (
        "HUMAN", "Simulus", ("Craftax-Symbolic-v1",), (), None)
    assert [b.has_tasks for b in BENCHMARKS.values()] == [True, True, True, False]
    assert [b.baselines for b in BENCHMARKS.values()] == ["finals", "finals", "curves", None]
    assert atari.reference_scores is not None and all(b.reference_scores is None for b in (dmc, craftax, gym))
    assert gym.resolve_id is None and FALLBACK == "gym"
    assert atari.resolve_rank > dmc.resolve_rank  # DMC and Craftax ids are tried before ale-py is asked
    with pytest.raises(dataclasses.FrozenInstanceError):
        atari.title = "x"  # type: ignore[misc]


def test_every_function_reference_resolves():
    for b in BENCHMARKS.values():
        for field in ("normaliser", "resolve_id", "scored", "maker", "reference_scores"):
            ref = getattr(b, field)
            if isinstance(ref, str):
                assert callable(resolve(ref)), (b.name, field, ref)
    with pytest.raises(ValueError, match="module:function"):
        resolve("simulus.benchmarks")


def test_task_lists_come_from_the_records():
    from simulus.evaluation.scores import benchmark_tasks

    atari = benchmark_tasks("atari")
    assert len(atari) == 26 and "Breakout" in atari and "Pong" in atari
    dmc = benchmark_tasks("dmc")
    assert len(dmc) == 18 and "walker-run" in dmc
    assert benchmark_tasks("craftax") == ("Craftax-Symbolic-v1",)
    assert benchmark_tasks("gym") == ()


@pytest.mark.parametrize(
    "env_id, kind, scored_in",
    [
        ("Breakout", "atari", "atari"),
        ("breakout", "atari", "atari"),
        ("ALE/Pong-v5", "atari", "atari"),
        ("SpaceInvaders", "atari", "gym"),  # an ALE game outside Atari 100K: raw returns
        ("walker-run", "dmc", "dmc"),
        ("DMC/walker-run-v0", "dmc", "dmc"),
        ("Craftax-Symbolic-v1", "craftax", "craftax"),
        ("CartPole-v1", "gym", "gym"),
    ],
)
def test_benchmark_of(env_id, kind, scored_in):
    if env_id == "SpaceInvaders":
        pytest.importorskip("ale_py")  # only the 26 Atari 100K games resolve without ale-py
    assert env_kind(env_id) == kind
    assert benchmark_of(env_id) == scored_in


def test_registry_reexports_the_registry_functions():
    from simulus.envs import registry

    assert registry.benchmark_of is benchmark_of and registry.env_kind is env_kind
    assert registry.canonical_env_id("breakout") == "Breakout"
    assert registry.canonical_env_id("DMC/walker-run-v0") == "walker-run"
    assert registry.canonical_env_id("CartPole-v1") == "CartPole-v1"


def test_unknown_benchmark_names_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown benchmark 'minigrid'; expected one of atari, dmc, craftax, gym"):
        benchmark("minigrid")
    with pytest.raises(ValueError, match="unknown benchmark"):
        benchmark(["atari"])  # type: ignore[arg-type]
    assert benchmark("dmc") is BENCHMARKS["dmc"]


def test_the_registry_is_import_light():
    code = ("import sys, simulus.benchmarks\n"
            "heavy = [m for m in sys.modules if m.split('.')[0] in ('torch', 'lightning', 'gymnasium', 'numpy')]\n"
            "assert not heavy, heavy\n")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_public_names_derived_from_the_registry():
    from simulus.evaluation import report, results, scores

    assert results.BENCHMARKS == scores.BENCHMARKS == ("atari", "dmc", "craftax", "gym")
    assert report.BENCHMARK_TITLES == {n: b.title for n, b in BENCHMARKS.items()}
    assert report.SCORE_LABELS == {n: b.score_label for n, b in BENCHMARKS.items()}
    assert scores.NORMALIZATION == {n: b.normalization for n, b in BENCHMARKS.items()}
    assert (scores.DMC_MAX_RETURN, scores.CRAFTAX_MAX_REWARD, scores.CRAFTAX_TASK) == (
        benchmarks.DMC_MAX_RETURN, benchmarks.CRAFTAX_MAX_REWARD, benchmarks.CRAFTAX_TASK)


# --------------------------------------------------------------------------- a new record


class _ToyEnv:
    def __init__(self, cfg, train, seed):
        self.cfg, self.train, self.seed = cfg, train, seed


def _toy_id(env_id: str) -> str | None:
    return "Toy-v0" if env_id.lower().replace("_", "-") in ("toy-v0", "toy", "toys/toy-v0") else None


TOY = Benchmark(
    name="toy",
    title="Toy-10",
    normalization="return / 10",
    score_label="return / 10",
    normaliser=10.0,
    tasks=("Toy",),
    id_prefixes=("toys",),
    resolve_id=_toy_id,
    maker=lambda cfg, *, train, seed: _ToyEnv(cfg, train, seed),
    baselines=None,
)


@pytest.fixture()
def toy(monkeypatch):
    monkeypatch.setitem(BENCHMARKS, "toy", TOY)
    return TOY


def test_a_new_record_is_picked_up_without_other_edits(toy, tmp_path):
    from simulus.envs.registry import EnvConfig, canonical_env_id, make_env
    from simulus.evaluation.report import build_report, write_report
    from simulus.evaluation.results import ResultError, load_result, validate_result, write_result
    from simulus.evaluation.scores import benchmark_tasks, canonical_task, list_baselines, normalize_score
    from simulus.sweep import config_benchmark

    # envs: recognised, canonicalised, built by its maker
    assert env_kind("toy") == benchmark_of("TOY-v0") == "toy" and canonical_env_id("toy") == "Toy-v0"
    env = make_env(EnvConfig(id="toy"), train=False, seed=3)
    assert isinstance(env, _ToyEnv) and (env.cfg.id, env.train, env.seed) == ("toy", False, 3)
    assert benchmark_of("CartPole-v1") == "gym" and benchmark_of("Breakout") == "atari"

    # scores
    assert benchmark_tasks("toy") == ("Toy",)
    assert canonical_task("toy", "toys/Toy-v3") == canonical_task("toy", "Toy-v0") == "Toy"
    assert canonical_task("toy", "Other-v0") is None
    assert normalize_score("toy", "Toy", 5.0) == 0.5 and list_baselines("toy") == []
    assert config_benchmark("toy") == "toy"

    # results validation accepts it (and still refuses unknown names)
    for seed in range(3):
        write_result(tmp_path / "runs" / f"toy_{seed}", benchmark="toy", env_id="Toy-v0", seed=seed,
                     final_returns=[float(seed), 2.0 * seed])
    assert load_result(tmp_path / "runs" / "toy_0" / "results.json")["benchmark"] == "toy"
    with pytest.raises(ResultError, match=r"unknown benchmark 'toy2' \(expected one of \('atari', 'dmc', "
                                          r"'craftax', 'gym', 'toy'\)\)"):
        validate_result({"format": "simulus-result/1", "benchmark": "toy2", "env_id": "x", "seed": 0,
                         "final_mean_return": 1.0})

    # the report: title, normalisation, label
    report = build_report([tmp_path / "runs"], None, [], reps=50, seed=0)
    assert report.benchmark == "toy" and list(report.methods) == ["Simulus (this repo)"]
    assert report.to_json()["normalization"] == "return / 10"
    assert "optimality_gap" in report.metrics
    written = write_report(report, tmp_path / "report", figures=False)
    markdown = written["markdown"].read_text()
    assert markdown.startswith("# Simulus report: Toy-10\n") and "- Normalised score: return / 10." in markdown


def test_the_report_cli_offers_a_new_record(toy, tmp_path, capsys):
    from simulus.evaluation.report import main

    for seed in range(2):
        from simulus.evaluation.results import write_result

        write_result(tmp_path / "runs" / f"toy_{seed}", benchmark="toy", env_id="Toy-v0", seed=seed,
                     final_returns=[1.0 + seed])
    assert main([str(tmp_path / "runs"), "--benchmark", "toy", "--reps", "20", "--no-figures",
                 "--out", str(tmp_path / "out")]) == 0
    assert capsys.readouterr().out.startswith("Toy-10: 1 method(s)\n")
