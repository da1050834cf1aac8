"""benchmarks/epoch_profile.py (issue 42): real epochs of a config, timed per phase, on the tiny config."""

import json
import subprocess
import sys

from helpers.tiny import ROOT, TINY, quiet_env


def test_epoch_profile_times_every_phase_and_lists_top_ops():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "epoch_profile.py"), "--config", TINY,
                          "--epochs", "2", "--warmup", "0"], capture_output=True, text=True, env=quiet_env(),
                         timeout=300, check=True).stdout
    row = json.loads(out.strip().splitlines()[-1])
    assert row["epochs"] == 2 and len(row["epoch_s_each"]) == 2
    phases = row["phases"]
    for name in ("collect", "world_model", "controller", "eval", "checkpoint"):
        assert phases[name]["s_per_epoch"] > 0, name
    assert phases["collect"]["count"] == 40 and phases["world_model"]["count"] == 2
    # the phases, evaluation and checkpoint and the rest make up the epoch
    assert abs(sum(p["s_per_epoch"] for p in phases.values()) - row["epoch_s"]) < 0.01 * row["epoch_s"] + 1e-3
    assert len(row["top_ops"]) == 15 and all(op["op"].startswith("aten::") for op in row["top_ops"])
    assert "collect" in out.split("\n{")[0]  # the table came first
