"""``simulus sweep`` (issue 16): a tasks x seeds campaign through submitit, its manifest,
status, resume after a killed run, preemption requeue, report, and the SLURM job array
(checked with submitit's own mocked SLURM, nothing submitted). Everything on CPU.

The campaign (module fixture): a 2-task x 2-seed sweep of ``configs/tiny.yaml`` through the
local launcher, 2 runs at a time. A test-only callback (written to a temporary module, added
with ``--trainer.callbacks+=``) acts at the start of a run's second epoch, once:
``Acrobot-v1/seed_1`` SIGKILLs its ``simulus fit`` (an OOM kill), ``CartPole-v1/seed_1`` sends
SIGTERM to its job (a preemption). Then status, report, resume, status, report.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

from helpers.tiny import CONFIGS, TINY

from simulus import sweep
from simulus.sweep import main

TINY_FILE = str(Path(TINY).resolve())  # as the manifest records it
TASKS = ["CartPole-v1", "Acrobot-v1"]
KILLED, PREEMPTED = "Acrobot-v1/seed_1", "CartPole-v1/seed_1"
FAULT_OVERRIDE = "--trainer.callbacks+=sweep_faults.Fault"

FAULTS = '''"""Test-only faults for sweep runs, at the start of a run's second epoch (once per run)."""
import json, os, signal, time
from pathlib import Path

import lightning.pytorch as pl


class Fault(pl.Callback):
    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch != 1:
            return
        root = Path(trainer.default_root_dir)
        action = json.loads(os.environ.get("SWEEP_TEST_FAULTS", "{}")).get(f"{root.parent.name}/{root.name}")
        marker = root / "fault-fired"
        if action is None or marker.exists():
            return
        marker.write_text(action)
        if action == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        os.kill(os.getppid(), getattr(signal, action))  # the run's submitit job: a preemption
        for _ in range(400):  # wait for the job's SIGTERM
            if trainer.received_sigterm:
                return
            time.sleep(0.05)
'''


def run(*argv: str) -> SimpleNamespace:
    """``simulus sweep ARGV`` in this process: exit status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return SimpleNamespace(rc=rc, out=out.getvalue(), err=err.getvalue())


def state_of(run_dir: Path) -> dict:
    return json.loads((run_dir / sweep.RUN_STATE_FILENAME).read_text())


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    base = tmp_path_factory.mktemp("campaign")
    mods = base / "mods"
    mods.mkdir()
    (mods / "sweep_faults.py").write_text(FAULTS)
    out = base / "sweep"
    stages = SimpleNamespace(dir=out)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(mods), os.environ.get("PYTHONPATH")])))
        mp.setenv("OMP_NUM_THREADS", "1")
        mp.setenv("PYTHONWARNINGS", "ignore")
        mp.setenv("SWEEP_TEST_FAULTS", json.dumps({KILLED: "kill", PREEMPTED: "SIGTERM"}))
        stages.sweep = run("--config", TINY, "--tasks", *TASKS, "--seeds", "0", "1", "--out", str(out),
                           "--launcher", "local", "--parallelism", "2", "--no-check", "--", FAULT_OVERRIDE)
        stages.status = run("status", str(out))
        stages.status_json = json.loads(run("status", str(out), "--json").out)
        stages.report = run("report", str(out), "--reps", "200", "--no-figures", "--require-complete")
        stages.report_json = json.loads((out / "report" / "report.json").read_text())
        stages.mtimes = {p: p.stat().st_mtime_ns for p in out.glob("*/seed_*/results.json")}
        stages.resume = run("resume", str(out))
        stages.status_after = run("status", str(out))
        stages.report_after = run("report", str(out), "--reps", "200", "--no-figures", "--require-complete")
        stages.report_md = (out / "report" / "report.md").read_text()
        stages.report_json_after = json.loads((out / "report" / "report.json").read_text())
    return stages


def test_local_sweep_runs_the_grid_and_writes_the_manifest(campaign):
    assert campaign.sweep.rc == 1, campaign.sweep.err  # one run was killed
    manifest = sweep.load_manifest(campaign.dir)
    assert manifest["format"] == sweep.MANIFEST_FORMAT and manifest["benchmark"] == "gym"
    assert manifest["overrides"] == [FAULT_OVERRIDE]
    assert manifest["config"]["path"] == TINY_FILE
    runs = {r["id"]: r for r in manifest["runs"]}
    assert sorted(runs) == sorted(f"{t}/seed_{s}" for t in TASKS for s in (0, 1))
    for run_id, entry in runs.items():
        task, seed = entry["task"], entry["seed"]
        assert entry["run_dir"] == run_id and entry["state"] == "done"
        args = entry["overrides"]
        assert args[:2] == ["--config", TINY_FILE] and FAULT_OVERRIDE in args
        assert args[args.index("--data.env.id") + 1] == task
        assert args[args.index("--seed_everything") + 1] == str(seed)
        assert args[args.index("--trainer.default_root_dir") + 1] == str(campaign.dir / run_id)
        assert all(s["launcher"] == "local" for s in entry["submissions"])
        result = json.loads((campaign.dir / run_id / "results.json").read_text())
        assert (result["env_id"], result["seed"], result["env_steps"]) == (task, seed, 80)
    assert len(runs[KILLED]["submissions"]) == 2 and len(runs["CartPole-v1/seed_0"]["submissions"]) == 1
    assert [h["command"] for h in manifest["history"]] == ["sweep", "resume"]
    for run_id in runs:
        assert f"started  {run_id}" in campaign.sweep.out
    assert f"failed   {KILLED}: simulus fit was killed by SIGKILL" in campaign.sweep.out


def test_status_table_shows_state_env_steps_and_score(campaign):
    assert campaign.status.rc == 0
    lines = {line.split()[0]: line.split() for line in campaign.status.out.splitlines()[2:-1]}
    assert campaign.status.out.splitlines()[1].split()[:5] == ["run", "state", "env", "steps", "score"]
    assert lines[KILLED][1:4] == ["failed", "40", "-"]  # it died after the epoch-0 checkpoint (40 env steps)
    assert "killed by SIGKILL" in " ".join(lines[KILLED])
    for run_id in ("CartPole-v1/seed_0", PREEMPTED, "Acrobot-v1/seed_0"):
        assert lines[run_id][1:3] == ["done", "80"]
        float(lines[run_id][3])  # the final score
    assert campaign.status.out.splitlines()[-1] == "4 runs: 3 done, 0 running, 0 pending, 1 failed"
    by_id = {s["run_id"]: s for s in campaign.status_json}
    assert by_id[KILLED]["state"] == "failed" and not by_id[KILLED]["live"]
    done = json.loads((campaign.dir / "CartPole-v1/seed_0/results.json").read_text())
    assert by_id["CartPole-v1/seed_0"]["score"] == pytest.approx(done["final_mean_return"])
    assert campaign.status_after.out.splitlines()[-1] == "4 runs: 4 done, 0 running, 0 pending, 0 failed"


def test_resume_after_a_killed_run_reruns_it_alone_from_its_last_checkpoint(campaign):
    assert campaign.resume.rc == 0, campaign.resume.err
    assert f"resuming 1 run(s) of {campaign.dir} (1 from their last checkpoint, 0 from the start): {KILLED}" \
        in campaign.resume.out
    killed = campaign.dir / KILLED
    log = (killed / "fit.log").read_text()
    second = log.split("===== simulus sweep:")[2]
    assert "--ckpt_path last" in second and "resuming from" in second and "epoch=0" in second
    state = state_of(killed)
    assert (state["state"], state["attempt"], state["resumed"]) == ("done", 2, True)
    for path, mtime in campaign.mtimes.items():  # finished runs were left alone
        assert path.stat().st_mtime_ns == mtime
    again = run("resume", str(campaign.dir))
    assert again.rc == 0 and "nothing to resume" in again.out and "4 of 4 runs done" in again.out


def test_preempted_job_checkpoints_and_requeues_itself(campaign):
    """SIGTERM to a running job (SLURM's preemption, tested locally): the job stops simulus
    fit at its last epoch checkpoint, submitit's checkpointing (SweepJob.checkpoint) requeues
    it, and the requeued job resumes from last.ckpt, within the one sweep."""
    run_dir = campaign.dir / PREEMPTED
    state = state_of(run_dir)
    assert state["state"] == "done" and state["attempt"] == 2
    assert [p["signal"] for p in state["preemptions"]] == ["SIGTERM"]
    first, second = (run_dir / "fit.log").read_text().split("===== simulus sweep:")[1:]
    command = lambda attempt: attempt.splitlines()[1]  # noqa: E731 - "===== simulus fit ARGS"
    assert "stopped by SIGTERM" in first and "--ckpt_path" not in command(first)
    assert command(second).endswith("--ckpt_path last") and "resuming from" in second
    manifest = sweep.load_manifest(campaign.dir)
    entry = next(r for r in manifest["runs"] if r["id"] == PREEMPTED)
    assert len(entry["submissions"]) == 1  # requeued by submitit, not resubmitted
    assert f"done     {PREEMPTED}" in campaign.sweep.out and "(2 attempts)" in campaign.sweep.out


def test_report_counts_runs_per_task_and_refuses_to_call_a_partial_sweep_complete(campaign):
    partial = campaign.report
    assert partial.rc == 1  # --require-complete
    assert "INCOMPLETE: 3 of 4 runs done" in partial.out and f"{KILLED} (failed)" in partial.out
    assert "sweep NOT complete" in partial.out and "\nsweep complete" not in partial.out
    rows = {line.split()[0]: line.split()[1] for line in partial.out.splitlines() if line.split()[:1] in ([t] for t in TASKS)}
    assert rows["CartPole-v1"] == "2/2" and rows["Acrobot-v1"] == "1/2"
    assert campaign.report_json["sweep"]["complete"] is False
    assert campaign.report_json["methods"]["Simulus (this repo)"]["n_tasks"] == 2

    full = campaign.report_after
    assert full.rc == 0 and "all 4 runs of the sweep are done" in full.out and "\nsweep complete" in full.out
    assert "(2 tasks x 2 runs)" in full.out
    assert campaign.report_json_after["sweep"]["complete"] is True
    assert len(campaign.report_json_after["inputs"]["used"]) == 4
    assert "## Sweep" in campaign.report_md and "**Complete.**" in campaign.report_md
    assert "## Aggregates" in campaign.report_md


def test_manifest_refuses_another_config_or_other_overrides(campaign):
    path = campaign.dir / sweep.MANIFEST_FILENAME
    before = path.read_bytes()
    other = run("--config", str(CONFIGS / "quickstart.yaml"), "--tasks", "CartPole-v1", "--seeds", "2",
                "--out", str(campaign.dir), "--launcher", "local", "--", FAULT_OVERRIDE)
    assert other.rc == 2 and "holds the sweep of another config" in other.err and "nothing was changed" in other.err
    overrides = run("--config", TINY, "--tasks", "CartPole-v1", "--seeds", "2", "--out", str(campaign.dir),
                    "--launcher", "local", "--", "--trainer.max_epochs", "3")
    assert overrides.rc == 2 and "fit overrides are" in overrides.err
    same = run("--config", TINY, "--tasks", *TASKS, "--seeds", "0", "1", "--out", str(campaign.dir),
               "--launcher", "local", "--", FAULT_OVERRIDE)
    assert same.rc == 2 and "already in the sweep" in same.err
    assert path.read_bytes() == before
    # the same config (by name) and overrides extend the sweep: a dry run shows what would be appended
    extend = run("--config", "tiny", "--tasks", *TASKS, "--seeds", "0", "1", "2", "--out", str(campaign.dir),
                 "--launcher", "local", "--dry-run", "--", FAULT_OVERRIDE)
    assert extend.rc == 0 and "would add to the sweep" in extend.out and "2 new run(s)" in extend.out
    assert "CartPole-v1/seed_2" in extend.out and "Acrobot-v1/seed_2" in extend.out
    assert path.read_bytes() == before


@pytest.mark.parametrize("args, message", [
    (["--config", TINY, "--tasks", "CartPol-v1", "--seeds", "0"], "unknown task 'CartPol-v1'"),
    (["--config", "atari", "--tasks", "Brekout", "--seeds", "0"], "unknown atari task 'Brekout'; did you mean Breakout?"),
    (["--config", "dmc", "--tasks", "walker-fly", "--seeds", "0"], "unknown dmc task 'walker-fly'"),
    (["--config", TINY, "--tasks", "all", "--seeds", "0"], "--tasks all needs a benchmark config"),
    (["--config", TINY, "--tasks", "CartPole-v1", "--seeds"], "--seeds is empty"),
    (["--config", TINY, "--tasks", "CartPole-v1", "--seeds", "1", "1"], "seed 1 is given twice"),
    (["--config", TINY, "--tasks", "--seeds", "0"], "--tasks is empty"),
    (["--config", "nonesuch", "--tasks", "all", "--seeds", "0"], "no shipped config of that name"),
    (["--config", TINY, "--tasks", "CartPole-v1", "--seeds", "0", "--", "--seed_everything", "3"],
     "the sweep sets --seed_everything for every run itself"),
])
def test_bad_input_is_a_clear_error_and_creates_nothing(tmp_path, args, message):
    out = tmp_path / "sweep"
    cut = args.index("--") if "--" in args else len(args)
    result = run(*args[:cut], "--out", str(out), "--launcher", "local", *args[cut:])
    assert result.rc == 2 and message in result.err, result.err
    assert not out.exists()


def test_a_directory_that_is_no_sweep_is_refused(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    result = run("--config", TINY, "--tasks", "CartPole-v1", "--seeds", "0", "--out", str(tmp_path), "--launcher", "local")
    assert result.rc == 2 and "holds no sweep.json: not a sweep" in result.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    for command in ("status", "resume", "report"):
        result = run(command, str(tmp_path))
        assert result.rc == 2 and "not a sweep directory" in result.err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_fit_override_typo_fails_before_anything_is_submitted(tmp_path):
    out = tmp_path / "sweep"
    result = run("--config", TINY, "--tasks", "CartPole-v1", "--seeds", "0", "--out", str(out), "--launcher", "local",
                 "--", "--trainer.max_epocks", "2")
    assert result.rc == 2 and "simulus fit rejects the sweep's arguments" in result.err
    assert "--trainer.max_epocks" in result.err and not out.exists()


def test_benchmark_configs_expand_their_task_lists(tmp_path):
    from simulus.evaluation.scores import benchmark_tasks

    for config, n_tasks in (("atari", 26), ("dmc", 18), ("craftax", 1)):
        result = run("--config", config, "--tasks", "all", "--seeds", "0", "1", "2", "3", "4", "--out",
                     str(tmp_path / config), "--launcher", "local", "--dry-run")
        assert result.rc == 0 and f"{5 * n_tasks} new run(s)" in result.out, result.err
        listed = [line.split(":")[0].strip() for line in result.out.splitlines()[1:]]
        assert listed == [f"{t}/seed_{s}" for t in benchmark_tasks(config) for s in range(5)]
        assert not (tmp_path / config).exists()
    names = run("--config", "atari", "--tasks", "breakout", "ALE/Pong-v5", "--seeds", "0", "--out", str(tmp_path / "a"),
                "--launcher", "local", "--dry-run")
    assert "Breakout/seed_0: simulus fit" in names.out and "Pong/seed_0: simulus fit" in names.out


def _sbatch_lines(folder: Path, array_id: str) -> list[str]:
    from submitit.core.core import Job

    return Job(folder, job_id=array_id).paths.submission_file.read_text().splitlines()


def test_slurm_launcher_submits_one_job_array_with_the_sbatch_parameters(tmp_path):
    """submitit's own mocked SLURM (sbatch, sacct and srun answered in process): nothing is submitted."""
    from submitit.core.test_core import MockedSubprocess
    from submitit.core.utils import DelayedSubmission

    out = tmp_path / "sweep"
    folder = out / "submitit" / "%j"
    mock = MockedSubprocess(known_cmds=["srun", "sacct"])
    with mock.context():
        result = run("--config", TINY, "--tasks", *TASKS, "--seeds", "0", "1", "--out", str(out), "--launcher", "slurm",
                     "--slurm.partition", "gpu", "--slurm.gpus_per_node", "1", "--slurm.timeout_min", "120",
                     "--slurm.array_parallelism", "3", "--slurm.cpus_per_task", "8", "--slurm.mem_gb", "32",
                     "--slurm.setup", "source .venv/bin/activate", "--no-check", "--", "--trainer.max_epochs", "2")
        assert result.rc == 0, result.err
        assert "submitted 4 run(s) to SLURM as job array 12 (12_0 .. 12_3)" in result.out
        manifest = sweep.load_manifest(out)
        assert [r["job_id"] for r in manifest["runs"]] == ["12_0", "12_1", "12_2", "12_3"]
        assert all(r["launcher"] == "slurm" for r in manifest["runs"])
        assert manifest["launcher"]["slurm"]["partition"] == "gpu"
        lines = _sbatch_lines(folder, "12")
        for expected in ("#SBATCH --array=0-3%3", "#SBATCH --partition=gpu", "#SBATCH --gpus-per-node=1",
                         "#SBATCH --time=120", "#SBATCH --cpus-per-task=8", "#SBATCH --mem=32GB", "#SBATCH --nodes=1",
                         "#SBATCH --ntasks-per-node=1", "#SBATCH --signal=USR2@90", "#SBATCH --job-name=simulus-sweep",
                         "source .venv/bin/activate"):
            assert expected in lines, (expected, lines)
        command = lines[-2] if lines[-1] == "" else lines[-1]
        assert command.startswith("srun ") and "-m submitit.core._submit" in command
        # every array task carries its own run, as a checkpointable callable
        from submitit.slurm.slurm import SlurmJob

        for entry in manifest["runs"]:
            job = SlurmJob(folder, entry["job_id"])
            delayed = DelayedSubmission.load(job.paths.submitted_pickle)
            assert isinstance(delayed.function, sweep.SweepJob)
            spec = delayed.function.spec
            assert spec.run_id == entry["id"] and spec.run_dir == str(out / entry["run_dir"])
            assert list(spec.fit_args) == entry["overrides"] and "--ckpt_path" not in spec.fit_args
            assert delayed._timeout_min == 120 and delayed._timeout_countdown == 20
            requeued = delayed.function.checkpoint()
            assert isinstance(requeued, DelayedSubmission) and requeued.function.spec == spec

        # status reads sacct; resume leaves queued jobs alone and resubmits ended ones as a new array
        mock.set_job_state("12", "PENDING", 4)
        status = run("status", str(out))
        assert status.out.splitlines()[-1] == "4 runs: 0 done, 0 running, 4 pending, 0 failed"
        assert "queued (job 12_0)" in status.out
        resume = run("resume", str(out))
        assert resume.rc == 0 and "nothing to resume" in resume.out and "4 queued or running" in resume.out
        mock.set_job_state("12", "FAILED", 4)
        status = run("status", str(out))
        assert status.out.splitlines()[-1] == "4 runs: 0 done, 0 running, 0 pending, 4 failed"
        assert "its job ended before the run started; see" in status.out
        resume = run("resume", str(out), "--slurm.partition", "long")
        assert resume.rc == 0 and "submitted 4 run(s) to SLURM as job array 13" in resume.out
        assert "#SBATCH --partition=long" in _sbatch_lines(folder, "13")
        manifest = sweep.load_manifest(out)
        assert [len(r["submissions"]) for r in manifest["runs"]] == [2, 2, 2, 2]


@pytest.mark.skipif(shutil.which("srun") is not None, reason="this machine has SLURM")
def test_slurm_launcher_without_slurm_is_a_clear_error(tmp_path):
    out = tmp_path / "sweep"
    result = run("--config", TINY, "--tasks", "CartPole-v1", "--seeds", "0", "--out", str(out), "--launcher", "slurm")
    assert result.rc == 2 and "srun" in result.err and "--launcher local" in result.err
    assert not (out / sweep.MANIFEST_FILENAME).exists()


def test_job_routes_preemption_signals_and_its_checkpoint_requeues_the_same_run(tmp_path):
    import cloudpickle

    spec = sweep.RunSpec(run_id="CartPole-v1/seed_0", run_dir=str(tmp_path / "run"), fit_args=("--config", TINY),
                         cwd=str(tmp_path))
    job = sweep.SweepJob(spec)
    previous = job._install_signal_handlers()
    try:
        for sig in (signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2):
            assert signal.getsignal(sig) == job._preempt
    finally:
        job._restore_signal_handlers(previous)
    assert signal.getsignal(signal.SIGTERM) == previous[signal.SIGTERM]
    copy = cloudpickle.loads(cloudpickle.dumps(job))
    assert copy.spec == spec and copy._proc is None
    requeued = job.checkpoint()
    assert requeued.function is not job and requeued.function.spec == spec


def test_child_turns_lightning_slurm_auto_requeue_off(monkeypatch):
    """Inside a SLURM job the requeue is submitit's: Lightning's SLURMEnvironment (its own
    SIGUSR1 requeue) must not be detected in the child."""
    from lightning.fabric.plugins.environments import SLURMEnvironment

    job = sweep.SweepJob(sweep.RunSpec(run_id="a/seed_0", run_dir="/nonexistent", fit_args=(), cwd="/"))
    env = job.child_env({"SLURM_NTASKS": "1", "SLURM_JOB_NAME": "simulus-sweep", "PATH": os.environ["PATH"]})
    assert env["SLURM_JOB_NAME"] == "interactive" and env[sweep.PARENT_PID_ENV] == str(os.getpid())
    monkeypatch.setenv("SLURM_NTASKS", env["SLURM_NTASKS"])
    monkeypatch.setenv("SLURM_JOB_NAME", env["SLURM_JOB_NAME"])
    assert not SLURMEnvironment.detect()
    assert "SLURM_JOB_NAME" not in job.child_env({"PATH": "/bin"})


def test_constants_match_the_modules_they_mirror():
    from simulus.data.datamodule import SIGTERM_EXIT
    from simulus.evaluation.results import RESULT_FILENAME

    assert sweep.SIGTERM_EXIT == SIGTERM_EXIT and sweep.RESULT_FILENAME == RESULT_FILENAME


def test_simulus_cli_dispatches_sweep(tmp_path, capsys):
    from simulus.cli import main as cli_main

    with pytest.raises(SystemExit) as exit_info:
        cli_main(["sweep", "status", str(tmp_path)])
    assert exit_info.value.code == 2 and "not a sweep directory" in capsys.readouterr().err


def test_importing_the_sweep_leaves_the_process_logging_alone():
    """submitit's import-time dictConfig would close every handler (absl's closes its stream:
    the process's stderr under pytest) and disable every existing logger."""
    code = textwrap.dedent("""
        import io, logging, sys
        stream = io.StringIO()
        handler = logging.StreamHandler(stream)
        mine = logging.getLogger("lightning.pytorch")
        mine.addHandler(handler)
        from simulus import sweep  # imports submitit
        import submitit
        assert not mine.disabled and handler in mine.handlers, "existing logger disabled"
        mine.warning("still here")
        assert "still here" in stream.getvalue()
        assert logging.getLogger("submitit").handlers
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
