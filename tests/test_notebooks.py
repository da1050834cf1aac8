"""The notebooks run on a fresh checkout: each is executed with nbclient, its parameters
(the cell tagged ``parameters``) overridden by a cell inserted after it, as papermill does."""

from __future__ import annotations

import json

import nbformat
import pytest
from nbclient import NotebookClient

from helpers.tiny import ROOT

NOTEBOOKS = ROOT / "notebooks"


def run_notebook(name: str, parameters: str, timeout: int = 300):
    """Execute ``notebooks/<name>`` (working directory: notebooks/) with ``parameters`` run
    after its parameters cell; any cell that raises fails the test (CellExecutionError)."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    tagged = [i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, f"{name}: needs exactly one cell tagged 'parameters'"
    nb.cells.insert(tagged[0] + 1, nbformat.v4.new_code_cell(parameters))
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    return nb


def _outputs(nb) -> list[tuple[int, list]]:
    return [(i, c.outputs) for i, c in enumerate(nb.cells) if c.cell_type == "code" and c.outputs]


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def test_notebooks_are_stored_without_outputs():
    for path in NOTEBOOKS.glob("*.ipynb"):
        nb = nbformat.read(path, as_version=4)
        nbformat.validate(nb)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert cell.outputs == [] and cell.execution_count is None, path.name


def test_imagination_notebook_without_a_run_says_how_to_make_one(tmp_path):
    """A fresh checkout has no run: one cell says what to do, the others run and show nothing."""
    runs = tmp_path / "runs"
    nb = run_notebook("imagination.ipynb", f"RUNS = Path({str(runs)!r})\nTRAIN_TINY = False")
    outputs = _outputs(nb)
    assert len(outputs) == 1, [i for i, _ in outputs]
    (_, (out,)), = outputs
    text = out["data"]["text/markdown"]
    assert f"no Breakout run under `{runs}`" in text
    assert "simulus fit --config configs/atari.yaml --data.env.id Breakout" in text
    assert "TRAIN_TINY = True" in text and "CHECKPOINT" in text
    assert not runs.exists()  # nothing trained, nothing written


def test_imagination_notebook_names_a_missing_checkpoint(tmp_path):
    missing = tmp_path / "nope" / "last.ckpt"
    nb = run_notebook("imagination.ipynb", f"CHECKPOINT = {str(missing)!r}")
    (_, (out,)), = _outputs(nb)
    assert f"`{missing}` does not exist" in out["data"]["text/markdown"]


@pytest.mark.slow
def test_imagination_notebook_trains_a_tiny_run(tmp_path):
    pytest.importorskip("ale_py")
    runs = tmp_path / "runs"
    nb = run_notebook("imagination.ipynb", f"RUNS = Path({str(runs)!r})\nTRAIN_TINY = True", timeout=600)
    assert (runs / "notebook" / "tiny-breakout" / "checkpoints" / "last.ckpt").is_file()
    assert _images(nb) == 2  # reconstructions and the open-loop rollout
    text = "".join(o.get("text", "") for _, outs in _outputs(nb) for o in outs)
    assert "80 stored steps, 80 env steps" in text


def test_report_notebook_runs_on_published_scores(tmp_path):
    out = tmp_path / "report"
    nb = run_notebook("report.ipynb", f"REPS = 200\nOUT = Path({str(out)!r})")
    data = json.loads((out / "report.json").read_text())
    assert set(data["methods"]) == {"Simulus", "dreamerv3", "REM"} and data["shared_tasks"]["n_tasks"] == 26
    assert [(p["x"], p["y"]) for p in data["probability_of_improvement"]] == [("Simulus", "dreamerv3"), ("Simulus", "REM")]
    assert _images(nb) == 3  # aggregates, probability of improvement, performance profile (no curves published)
    html = "".join(o.get("data", {}).get("text/html", "") for _, outs in _outputs(nb) for o in outs)
    assert "P(X &gt; Y)" in html or "P(X > Y)" in html
