"""``simulus sweep`` and multi-process training on a real SLURM (issue 47): a one-node cluster
that ``scripts/slurm_local.sh`` starts for this module (munge, slurmctld, slurmd under
``$SIMULUS_SLURM_DIR``, default /tmp/simulus-slurm) and stops afterwards.

Marked ``slurm``, excluded from the default run: ``bash scripts/test.sh -m slurm tests/test_slurm.py``
(CI runs it after the default suite, as root: the script installs SLURM with apt-get where it is
missing). Skipped, naming why, where the cluster cannot be had (not root and no SLURM installed).

Everything runs on the tiny config. One module fixture (``campaign``) submits it all at once, so that
the node's two CPUs stay busy, and watches it to the end:

- ``limit``: one run with a 2-minute time limit (SLURM sends the signal up to 30 s early: 1 minute
  could come before the run's first checkpoint on a busy machine), held after its epoch-0 checkpoint until SLURM's
  warning signal (submitit's ``--signal=USR2@5``) stops it; submitit requeues it.
- ``preempt``: CartPole-v1 seeds 0 and 1, each held after its epoch-0 checkpoint; the test then
  ``scontrol requeue``s seed 0's job and ``scancel --signal=USR1 --batch``es seed 1's.
- ``grid``: a 2-task x 2-seed sweep, one job array, whose states ``simulus sweep status`` is asked
  for every second; ``local``: the same grid through the local launcher (a subprocess).
- ``srun --ntasks 2`` of ``simulus fit`` with DDP over gloo, ranks from Lightning's SLURMEnvironment.

Holding a run (``tests/helpers/slurm_gate.py``) changes nothing it computes: every run's results
must equal the uninterrupted grid's.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from helpers.tiny import HELPERS, ROOT, TINY

from simulus import sweep
from simulus.sweep import main

pytestmark = pytest.mark.slurm

SCRIPT = ROOT / "scripts" / "slurm_local.sh"
SLURM_DIR = Path(os.environ.get("SIMULUS_SLURM_DIR", "/tmp/simulus-slurm"))
TASKS = ["CartPole-v1", "Acrobot-v1"]
GATE = "--trainer.callbacks+=slurm_gate.Gate"  # in every sweep here: the same fit arguments everywhere
NO_GPU = ["--slurm.gpus_per_node", "0"]
DEADLINE_S = 420


def run(*argv: str) -> SimpleNamespace:
    """``simulus sweep ARGV`` in this process: exit status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return SimpleNamespace(rc=rc, out=out.getvalue(), err=err.getvalue())


def slurm(*cmd: str, check: bool = True) -> str:
    proc = subprocess.run(list(cmd), capture_output=True, text=True, timeout=60)
    if check and proc.returncode:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr}")
    return proc.stdout


def job_fields(job_id: str) -> dict[str, str]:
    text = slurm("scontrol", "show", "job", "--oneliner", job_id)
    return dict(w.split("=", 1) for w in text.split() if "=" in w)


def job_ids(sweep_dir: Path) -> dict[str, str]:
    return {r["id"]: r["job_id"] for r in sweep.load_manifest(sweep_dir)["runs"]}


def results(run_dir: Path) -> dict:
    data = json.loads((run_dir / "results.json").read_text())
    return {k: data[k] for k in ("env_id", "seed", "env_steps", "final_returns", "eval_curve")}


def state_of(run_dir: Path) -> dict:
    return json.loads((run_dir / sweep.RUN_STATE_FILENAME).read_text())


def attempts_of(run_dir: Path) -> list[str]:
    return (run_dir / "fit.log").read_text().split("===== simulus sweep:")[1:]


@pytest.fixture(scope="module")
def cluster():
    """The one-node cluster: started here, stopped (no daemon left) at the end of the module."""
    if sys.platform != "linux":
        pytest.skip("the test cluster needs Linux")
    env = {**os.environ, "SIMULUS_SLURM_DIR": str(SLURM_DIR)}
    t0 = time.monotonic()
    proc = subprocess.run(["bash", str(SCRIPT), "start"], capture_output=True, text=True, env=env, timeout=900)
    start_s = time.monotonic() - t0
    last = (proc.stdout.strip().splitlines() or [""])[-1]
    if proc.returncode == 3:
        pytest.skip(f"no SLURM here: {last}")
    if proc.returncode:
        subprocess.run(["bash", str(SCRIPT), "stop"], env=env, capture_output=True, timeout=120)
        pytest.fail(f"scripts/slurm_local.sh start failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    conf = str(SLURM_DIR / "slurm.conf")
    try:
        yield SimpleNamespace(conf=conf, start_s=start_s, start_out=proc.stdout)
    finally:
        stop = subprocess.run(["bash", str(SCRIPT), "stop"], env=env, capture_output=True, text=True, timeout=300)
        print(f"\ntest cluster: started in {start_s:.1f} s", file=sys.stderr)
        assert stop.returncode == 0, stop.stdout + stop.stderr
        for pid_file in ("slurmctld.pid", "slurmd.pid", "munge/munged.pid"):
            assert not (SLURM_DIR / pid_file).exists(), f"{pid_file} left behind: {stop.stdout}"


@pytest.fixture(scope="module")
def env(cluster):
    """This process's environment for the module: the test cluster's config, the test callbacks,
    one thread a process. submitit's sbatch passes it on to the jobs (--export=ALL)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SLURM_CONF", cluster.conf)
        mp.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(HELPERS), os.environ.get("PYTHONPATH")])))
        mp.setenv("OMP_NUM_THREADS", "1")
        mp.setenv("PYTHONWARNINGS", "ignore")
        for name in [n for n in os.environ if n.startswith("SLURM_") and n != "SLURM_CONF"]:
            mp.delenv(name)  # not inside another allocation
        yield mp


def _wait_until(what: str, done, deadline: float, poll=None, diagnose=None, every: float = 1.0):
    while True:
        if poll is not None:
            poll()
        if done():
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}\n{diagnose() if diagnose else ''}")
        time.sleep(every)


@pytest.fixture(scope="module")
def campaign(env, tmp_path_factory):
    base = tmp_path_factory.mktemp("slurm")
    dirs = SimpleNamespace(limit=base / "limit", preempt=base / "preempt", grid=base / "grid", local=base / "local",
                           ddp=base / "ddp")
    held = [dirs.limit / "CartPole-v1/seed_0", dirs.preempt / "CartPole-v1/seed_0", dirs.preempt / "CartPole-v1/seed_1"]
    env.setenv("SIMULUS_TEST_GATE", os.pathsep.join(map(str, held)))
    c = SimpleNamespace(dirs=dirs, base=base, seen={}, scheduler_seen={}, actions={}, stopped={})
    t0 = time.monotonic()
    deadline = t0 + DEADLINE_S

    def diagnose() -> str:
        return slurm("squeue", "--array", "--states=all", "--format=%i %T %r %M", check=False) + "\n".join(
            f"{d}: {run('status', str(d)).out}" for d in (dirs.limit, dirs.preempt, dirs.grid) if d.exists())

    # first: the runs that will be held, so that they start at once
    c.limit = run("--config", TINY, "--tasks", "CartPole-v1", "--seeds", "0", "--out", str(dirs.limit), "--launcher",
                  "slurm", *NO_GPU, "--slurm.timeout_min", "2", "--slurm.signal_delay_s", "5", "--no-check", "--", GATE)
    c.preempt = run("--config", TINY, "--tasks", "CartPole-v1", "--seeds", "0", "1", "--out", str(dirs.preempt),
                    "--launcher", "slurm", *NO_GPU, "--no-check", "--", GATE)
    c.grid = run("--config", TINY, "--tasks", *TASKS, "--seeds", "0", "1", "--out", str(dirs.grid), "--launcher",
                 "slurm", *NO_GPU, "--no-check", "--", GATE)
    c.submitted_s = time.monotonic() - t0
    for name in ("limit", "preempt", "grid"):
        assert getattr(c, name).rc == 0, (name, getattr(c, name).err)
    # the same grid through the local launcher, beside the cluster's jobs (the same two CPUs)
    local_log = open(base / "local.log", "w")
    local = subprocess.Popen([sys.executable, "-m", "simulus.sweep", "--config", TINY, "--tasks", *TASKS, "--seeds",
                              "0", "1", "--out", str(dirs.local), "--launcher", "local", "--parallelism", "1",
                              "--no-check", "--", GATE], stdout=local_log, stderr=subprocess.STDOUT, text=True)
    # two ranks through srun, queued behind the sweeps (they need both CPUs)
    ddp_cmd = ["srun", "--ntasks", "2", "--ntasks-per-node", "2", "--nodes", "1", "--cpus-per-task", "1", "--time", "10",
               "--job-name", "simulus-ddp", sys.executable, "-m", "simulus.cli", "fit", "--config", TINY,
               "--trainer.default_root_dir", str(dirs.ddp), "--trainer.accelerator", "cpu", "--trainer.strategy", "ddp",
               "--trainer.devices", "2", "--trainer.num_nodes", "1", "--model.schedule.collection_epochs", "4",
               "--trainer.callbacks+=ddp_probe.DDPProbe", f"--trainer.callbacks.out_dir={dirs.ddp / 'probe'}",
               "--trainer.callbacks+=slurm_gate.ClusterProbe"]
    ddp_log = open(base / "ddp.log", "w")
    ddp_runs: list[subprocess.Popen] = []
    preempt_ids = job_ids(dirs.preempt)

    def start_ddp() -> None:
        # once the cluster has run a job (an srun the moment the cluster is up was refused: "More
        # processors requested than permitted"), and again if so refused
        if not ddp_runs and not any((dirs.grid / r).joinpath("results.json").exists() for r in job_ids(dirs.grid)):
            return
        if ddp_runs and (ddp_runs[-1].poll() is None or ddp_runs[-1].returncode == 0 or len(ddp_runs) >= 3
                         or "More processors requested" not in (base / "ddp.log").read_text()):
            return
        ddp_log.write(f"===== srun attempt {len(ddp_runs) + 1}\n")
        ddp_log.flush()
        ddp_runs.append(subprocess.Popen(ddp_cmd, stdout=ddp_log, stderr=subprocess.STDOUT, text=True))

    def poll() -> None:
        start_ddp()
        # the grid as simulus sweep status sees it, and its jobs as SLURM sees them
        manifest = sweep.load_manifest(dirs.grid)
        for s in sweep.observe_runs(dirs.grid, manifest):
            seq = c.seen.setdefault(s.run_id, [])
            if not seq or seq[-1][0] != s.state:
                seq.append((s.state, s.note))
        for run_id, state in sweep._scheduler_states(manifest).items():
            seq = c.scheduler_seen.setdefault(run_id, [])
            if not seq or seq[-1] != state:
                seq.append(state)
        # preempt each held run once it waits at the gate (its epoch-0 checkpoint written)
        for seed, action in ((0, "requeue"), (1, "usr1")):
            run_dir = dirs.preempt / f"CartPole-v1/seed_{seed}"
            with contextlib.suppress(OSError, ValueError):
                rstate = state_of(run_dir)
                if rstate.get("state") == "preempted":  # between the stop and the requeued attempt
                    c.stopped.setdefault(seed, rstate)
            if seed in c.actions or not (run_dir / "at-gate").exists():
                continue
            job = preempt_ids[f"CartPole-v1/seed_{seed}"]
            c.actions[seed] = {"job": job, "at": time.monotonic() - t0, "restarts_before": job_fields(job)["Restarts"],
                               "checkpoints": sorted(p.name for p in (run_dir / "checkpoints").glob("*.ckpt"))}
            if action == "requeue":
                slurm("scontrol", "requeue", job)
            else:
                slurm("scancel", "--signal=USR1", "--batch", job)

    def all_done() -> bool:  # every run has its results (or has failed) and every job has left the queue
        if local.poll() is None or not ddp_runs or ddp_runs[-1].poll() is None:
            return False
        if ddp_runs[-1].returncode and len(ddp_runs) < 3 and "More processors" in (base / "ddp.log").read_text():
            return False
        for d in (dirs.limit, dirs.preempt, dirs.grid):
            for r in sweep.load_manifest(d)["runs"]:
                rstate = {}
                with contextlib.suppress(OSError, ValueError):
                    rstate = state_of(d / r["run_dir"])
                if rstate.get("state") not in ("done", "failed"):
                    return False
        queue = slurm("squeue", "--noheader", "--array", "--states=PENDING,RUNNING,COMPLETING,REQUEUED,SUSPENDED",
                      "--format=%i", check=False)
        return not queue.strip()

    try:
        _wait_until("every run of the campaign", all_done, deadline, poll=poll, diagnose=diagnose)
        poll()  # the grid's jobs as they ended
    finally:
        for proc in (local, *ddp_runs):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(60)
        local_log.close()
        ddp_log.close()
    c.campaign_s = time.monotonic() - t0
    c.local_rc, c.local_out = local.returncode, (base / "local.log").read_text()
    c.ddp_rc, c.ddp_out = ddp_runs[-1].returncode, (base / "ddp.log").read_text()
    c.ddp_attempts = len(ddp_runs)
    for name in ("limit", "preempt", "grid", "local"):
        setattr(c, f"{name}_status", run("status", str(getattr(dirs, name))))
    c.grid_report = run("report", str(dirs.grid), "--reps", "200", "--no-figures", "--require-complete")
    c.local_report = run("report", str(dirs.local), "--reps", "200", "--no-figures", "--require-complete")
    (base / "timings.json").write_text(json.dumps({"submitted_s": c.submitted_s, "campaign_s": c.campaign_s}))
    return c


# --------------------------------------------------------------------------- 1. the job array


def test_grid_is_one_job_array_whose_states_status_reads_from_slurm(campaign):
    grid = campaign.dirs.grid
    assert "submitted 4 run(s) to SLURM as job array" in campaign.grid.out
    ids = job_ids(grid)
    arrays = {job_id.split("_")[0] for job_id in ids.values()}
    assert len(arrays) == 1 and sorted(j.split("_")[1] for j in ids.values()) == ["0", "1", "2", "3"]
    array = arrays.pop()
    for job_id in ids.values():
        fields = job_fields(job_id)
        assert fields["JobState"] == "COMPLETED" and fields["ArrayJobId"] == array, fields
    for run_id in ids:
        states = [s for s, _ in campaign.seen[run_id]]
        # every run was seen queued (behind the held runs), then running, then done
        assert states == ["pending", "running", "done"], (run_id, campaign.seen[run_id])
        assert campaign.seen[run_id][0][1] == f"queued (job {ids[run_id]})"
        assert campaign.scheduler_seen[run_id] == ["queued", "running", "ended"], campaign.scheduler_seen[run_id]
    assert campaign.grid_status.out.splitlines()[-1] == "4 runs: 4 done, 0 running, 0 pending, 0 failed"
    assert "error" not in campaign.grid_status.err.lower()  # sacct has no database here: squeue answered, quietly


def test_grid_report_equals_the_local_launchers(campaign):
    assert campaign.local_rc == 0, campaign.local_out[-3000:]
    assert campaign.grid_report.rc == 0 and campaign.local_report.rc == 0, campaign.grid_report.err
    reports = [json.loads((d / "report" / "report.json").read_text()) for d in (campaign.dirs.grid, campaign.dirs.local)]
    methods = [{k: v for k, v in r["methods"]["Simulus (this repo)"].items() if k != "sources"} for r in reports]
    assert methods[0] == methods[1] and methods[0]["n_tasks"] == 2 and methods[0]["runs_per_task"] == 2
    for task in TASKS:
        for seed in (0, 1):
            run_id = f"{task}/seed_{seed}"
            assert results(campaign.dirs.grid / run_id) == results(campaign.dirs.local / run_id)
            assert state_of(campaign.dirs.grid / run_id)["job_id"] == job_ids(campaign.dirs.grid)[run_id]


# --------------------------------------------------------------------------- 2. preemption


@pytest.mark.parametrize("seed, signal_name", [(0, "SIGTERM"), (1, "SIGUSR1")], ids=["scontrol-requeue", "scancel-usr1"])
def test_preempted_job_stops_at_its_checkpoint_is_requeued_and_resumes_exactly(campaign, seed, signal_name):
    run_id = f"CartPole-v1/seed_{seed}"
    run_dir = campaign.dirs.preempt / run_id
    action = campaign.actions[seed]
    assert action["checkpoints"] == ["epoch=0-step=4.ckpt", "last.ckpt"]  # held after its epoch-0 checkpoint
    state = state_of(run_dir)
    assert state["state"] == "done" and state["attempt"] == 2, state
    assert [p["signal"] for p in state["preemptions"]] == [signal_name]
    first, second = attempts_of(run_dir)
    assert "simulus: stopped by SIGTERM; the last checkpoint is intact" in first
    assert "--ckpt_path" not in first.splitlines()[1]
    assert second.splitlines()[1].endswith("--ckpt_path last")
    assert "resuming from" in second and "epoch=0-step=4.ckpt" in second
    # requeued, not resubmitted: the same array task, restarted once by SLURM
    fields = job_fields(action["job"])
    assert fields["JobState"] == "COMPLETED" and int(fields["Restarts"]) == int(action["restarts_before"]) + 1
    assert len(next(r for r in sweep.load_manifest(campaign.dirs.preempt)["runs"] if r["id"] == run_id)["submissions"]) == 1
    log = "".join(p.read_text() for p in (campaign.dirs.preempt / "submitit").glob(f"{action['job']}/*_log.err"))
    assert f"Caught signal {signal_name}" in log and "this job is preempted" in log
    assert "not requeued" not in log  # SLURM's own requeue is no failure
    # the same results as the uninterrupted run of the grid
    assert results(run_dir) == results(campaign.dirs.grid / run_id)


def test_first_attempt_exits_143_and_its_job_is_requeued(campaign):
    """The exit status of each held run's first simulus fit: 143, as the job recorded it."""
    for seed in (0, 1):
        stopped = campaign.stopped[seed]
        assert stopped["returncode"] == 143 and stopped["attempt"] == 1, stopped
        run_dir = campaign.dirs.preempt / f"CartPole-v1/seed_{seed}"
        log = (campaign.dirs.preempt / "submitit").glob(f"{campaign.actions[seed]['job']}/*_log.err")
        text = "".join(p.read_text() for p in log)
        assert "stopping simulus fit" in text
        first = attempts_of(run_dir)[0]
        assert "Received SIGTERM" in first and "stopped by SIGTERM" in first
    # status while requeued and after
    assert campaign.preempt_status.out.splitlines()[-1] == "2 runs: 2 done, 0 running, 0 pending, 0 failed"


# --------------------------------------------------------------------------- 3. the time limit


def test_time_limit_warning_checkpoints_and_resubmits(campaign):
    from submitit.core.utils import DelayedSubmission
    from submitit.slurm.slurm import SlurmJob

    assert campaign.limit.rc == 0, campaign.limit.err
    run_dir = campaign.dirs.limit / "CartPole-v1/seed_0"
    job = job_ids(campaign.dirs.limit)["CartPole-v1/seed_0"]
    state = state_of(run_dir)
    assert state["state"] == "done" and state["attempt"] >= 2, state
    assert state["preemptions"][0]["signal"] == "SIGUSR2"  # submitit's --signal=USR2@5, sent by SLURM
    assert all(p["signal"] == "SIGUSR2" for p in state["preemptions"])
    text = (Path(sweep.load_manifest(campaign.dirs.limit)["runs"][0]["folder"]).parent / job).glob("*_log.err")
    log = "".join(p.read_text() for p in text)
    assert "Caught signal SIGUSR2" in log and "this job is timed-out" in log
    fields = job_fields(job)
    assert fields["JobState"] == "COMPLETED" and fields["TimeLimit"] == "00:02:00"
    assert int(fields["Restarts"]) == len(state["preemptions"])
    # the timeout counted against --slurm.max_num_timeout (20): a timeout, not a preemption
    delayed = DelayedSubmission.load(SlurmJob(Path(sweep.load_manifest(campaign.dirs.limit)["runs"][0]["folder"]),
                                              job).paths.submitted_pickle)
    assert delayed._timeout_countdown == 20 - len(state["preemptions"])
    assert "resuming from" in attempts_of(run_dir)[-1]
    assert results(run_dir) == results(campaign.dirs.grid / "CartPole-v1/seed_0")


# --------------------------------------------------------------------------- 4. srun: two ranks


def test_srun_two_tasks_train_with_ddp_ranks_from_slurm(campaign):
    assert campaign.ddp_rc == 0, campaign.ddp_out[-4000:]
    run_dir = campaign.dirs.ddp
    ranks = [json.loads((run_dir / f"cluster_rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["environment"] for r in ranks] == ["SLURMEnvironment", "SLURMEnvironment"]
    assert [(r["global_rank"], r["SLURM_PROCID"]) for r in ranks] == [(0, "0"), (1, "1")]
    assert [r["local_rank"] for r in ranks] == [0, 1] and all(r["world_size"] == 2 and r["SLURM_NTASKS"] == "2"
                                                              for r in ranks)
    assert ranks[0]["pid"] != ranks[1]["pid"]
    probes = [json.loads((run_dir / "probe" / f"probe_rank{r}.json").read_text()) for r in (0, 1)]
    assert probes[0]["params"] == probes[1]["params"]  # the same weights on both ranks
    # each rank collected its own episodes; the shards add up to the env steps (2 epochs x 40)
    assert [p["local_env_steps"] for p in probes] == [40, 40] and all(p["env_steps"] == 80 for p in probes)
    assert sum(p["buffer"] for p in probes) == probes[0]["env_steps"]
    assert probes[0]["first_obs"] != probes[1]["first_obs"]
    assert (run_dir / "replay" / "rank0").is_dir() and (run_dir / "replay" / "rank1").is_dir()


# --------------------------------------------------------------------------- 5. bad input


@pytest.mark.parametrize("option, value, named", [
    ("--slurm.partition", "nonesuch", "--slurm.partition nonesuch"),
    ("--slurm.account", "refused", "--slurm.account refused"),
])
def test_a_setting_slurm_refuses_is_one_paragraph_and_leaves_nothing(env, tmp_path, option, value, named):
    out = tmp_path / "sweep"
    result = run("--config", TINY, "--tasks", "CartPole-v1", "--seeds", "0", "1", "--out", str(out), "--launcher",
                 "slurm", *NO_GPU, option, value, "--no-check")
    assert result.rc == 2
    message = result.err.strip().splitlines()[-1]
    assert message.startswith("simulus sweep: error: sbatch refused the job array:") and named in message, result.err
    assert "Nothing was submitted" in message and "Traceback" not in result.err
    assert not out.exists()
