"""``simulus sweep``: benchmark campaigns (tasks x seeds) on SLURM or one machine, through submitit.

    simulus sweep --config atari --tasks all --seeds 0 1 2 3 4 --out runs/sweeps/atari-100k \\
        --launcher slurm --slurm.partition gpu --slurm.gpus_per_node 1 --slurm.timeout_min 1440
    simulus sweep --config configs/tiny.yaml --tasks CartPole-v1 Acrobot-v1 --seeds 0 1 \\
        --out /tmp/sweep --launcher local --parallelism 2 -- --trainer.max_epochs 2
    simulus sweep status runs/sweeps/atari-100k       # pending / running / done / failed, env steps, scores
    simulus sweep resume runs/sweeps/atari-100k       # resubmit the runs that are not done (from last.ckpt)
    simulus sweep report runs/sweeps/atari-100k       # simulus report over the sweep's runs, with baselines

A sweep is a directory holding ``sweep.json`` (the manifest: the config, the shared
``simulus fit`` overrides, and every run's id, overrides, run directory and state) and
one run directory per run, ``<out>/<task>/seed_<seed>``. Each run is one submitit job
(:class:`SweepJob`) that runs ``simulus fit`` in a child process, with ``--ckpt_path
last`` once the run directory holds a checkpoint, writes the run's own state file
(``sweep_run.json``) and logs to ``fit.log``. ``--launcher slurm`` submits the runs as
one job array (``submitit.SlurmExecutor``); ``--launcher local`` runs them on this
machine, at most ``--parallelism`` at a time, through ``submitit.LocalExecutor``.

Preemption: SIGTERM, SIGUSR1 or submitit's own signal (SIGUSR2, sent by SLURM
``--signal`` before the time limit) reaching a job stops ``simulus fit`` cleanly (its
last epoch checkpoint is intact), and submitit's checkpointing requeues the job
(:meth:`SweepJob.checkpoint` returns a ``submitit.helpers.DelayedSubmission``), which
resumes from ``last.ckpt``. Lightning's own SLURM auto-requeue is turned off in the
child so that a job is requeued once, by submitit.

Nothing in a sweep directory is overwritten: a sweep is appended to (new tasks or
seeds of the same config and overrides) or refused.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import hashlib
import json
import logging
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from .atomic import write_text_atomic
from .entry import SIGTERM_EXIT
from .evaluation.results import RESULT_FILENAME

__all__ = [
    "MANIFEST_FILENAME",
    "MANIFEST_FORMAT",
    "RUN_STATE_FILENAME",
    "RunFailedError",
    "RunPreempted",
    "RunSpec",
    "RunStatus",
    "SweepError",
    "SweepJob",
    "load_manifest",
    "main",
    "observe_runs",
    "resolve_config",
]

MANIFEST_FILENAME = "sweep.json"
"""The sweep's manifest, in the sweep directory."""

MANIFEST_FORMAT = "simulus-sweep/1"
"""Format marker of ``sweep.json``."""

RUN_STATE_FILENAME = "sweep_run.json"
"""Each run's own state file (written by its job only), in its run directory."""

RUN_STATE_FORMAT = "simulus-sweep-run/1"

FIT_LOG_FILENAME = "fit.log"
"""``simulus fit``'s output, appended to by every attempt, in the run directory."""


LOCK_FILENAME = ".sweep.lock"
LOCAL_LAUNCHER_LOCK = ".local-launcher.lock"  # held by the `simulus sweep` process that runs local jobs
RUN_LOCK_FILENAME = ".sweep_run.lock"  # held by the job that runs a run
SUBMITIT_DIRNAME = "submitit"
STATES = ("pending", "running", "done", "failed")
LAUNCHERS = ("local", "slurm")


CHILD_COMMAND = "_fit"
"""``python -m simulus.sweep _fit ARGS``: ``simulus fit ARGS`` as a sweep job's child process."""

PARENT_PID_ENV = "SIMULUS_SWEEP_PARENT_PID"

RESERVED_OVERRIDES = ("-c", "--config", "--data.env", "--data.env.id", "--seed_everything",
                      "--trainer.default_root_dir", "--ckpt_path")
"""``simulus fit`` arguments the sweep sets for each run itself."""

LOCAL_TIMEOUT_MIN = 60 * 24 * 365
"""submitit's local executor kills a job at its timeout: a local run has no time limit (a year)."""

SLURM_DEFAULTS: dict[str, Any] = {
    "partition": None, "gpus_per_node": 1, "cpus_per_task": None, "mem_gb": None, "timeout_min": 1440,
    "array_parallelism": None, "account": None, "qos": None, "constraint": None, "signal_delay_s": 90,
    "max_num_timeout": 20, "job_name": None, "setup": [], "additional": {},
}
"""``--slurm.*`` options and their defaults (``array_parallelism`` None: every run at once)."""

LOCAL_DEFAULTS: dict[str, Any] = {"parallelism": 1, "gpus": None, "max_num_timeout": 3}
"""``--launcher local`` options (``gpus`` None: the GPUs this machine shows)."""

_SLURM_LIVE = {"PENDING": "queued", "REQUEUED": "queued", "REQUEUE_HOLD": "queued", "REQUEUE_FED": "queued",
               "CONFIGURING": "queued", "RESIZING": "queued", "SUSPENDED": "queued", "RUNNING": "running",
               "COMPLETING": "running", "SIGNALING": "running", "STAGE_OUT": "running"}


class SweepError(ValueError):
    """Bad input to ``simulus sweep`` (the message says what was wrong and how to fix it)."""


class RunFailedError(RuntimeError):
    """A sweep run's ``simulus fit`` failed (the message names the run and its log)."""


class RunPreempted(RuntimeError):
    """A sweep run was stopped by a preemption signal outside a submitit job (nothing requeues it)."""


# --------------------------------------------------------------------------- small helpers


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def import_submitit():
    """``import submitit`` without its logging set-up. At import, submitit calls
    ``logging.config.dictConfig``, which closes every logging handler of the process and
    disables every logger that exists (Lightning's and Simulus's among them); absl's
    handler (dm_control's) closes its stream on close, which may be the process's stderr.
    Here that step is skipped (``SUBMITIT_LOG_LEVEL=NOCONFIG`` for the import only) and
    submitit's own logger gets one handler of its own: warnings on stderr."""
    if "submitit" not in sys.modules:
        import logging

        previous = os.environ.get("SUBMITIT_LOG_LEVEL")
        os.environ["SUBMITIT_LOG_LEVEL"] = "NOCONFIG"
        try:
            import submitit  # noqa: F401
        finally:
            if previous is None:
                os.environ.pop("SUBMITIT_LOG_LEVEL", None)
            else:
                os.environ["SUBMITIT_LOG_LEVEL"] = previous
        logger = logging.getLogger("submitit")
        if not logger.handlers:
            handler = logging.StreamHandler()
            handler.setFormatter(logging.Formatter("%(name)s %(levelname)s (%(asctime)s) - %(message)s"))
            logger.addHandler(handler)
            logger.setLevel(logging.WARNING)
    return sys.modules["submitit"]


import_submitit()  # at once: any later ``from submitit... import`` must not configure logging


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as JSON to ``path`` atomically (:func:`simulus.atomic.write_text_atomic`)."""
    return write_text_atomic(path, json.dumps(data, indent=2, default=str) + "\n")


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def _pid_alive(pid: int | None) -> bool:
    """Whether process ``pid`` of this host is alive (a zombie is not)."""
    if not pid:
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    stat = Path(f"/proc/{int(pid)}/stat")
    with contextlib.suppress(OSError, IndexError):
        if stat.read_text().rsplit(")", 1)[1].split()[0] == "Z":
            return False
    return True


_EXIT_UNKNOWN = -(2**16)  # the child has exited, its status went to another waitpid


def _describe_exit(rc: int) -> str:
    if rc == _EXIT_UNKNOWN:
        return "exited (status unknown)"
    if rc < 0:
        with contextlib.suppress(ValueError):
            return f"was killed by {signal.Signals(-rc).name}"
        return f"was killed by signal {-rc}"
    if rc == SIGTERM_EXIT:
        return "was stopped by SIGTERM"
    return f"exited with status {rc}"


def _tail(path: Path, lines: int = 15) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 16_384))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


def _close_matches(word: str, choices: Sequence[str]) -> str:
    lowered = {c.lower(): c for c in choices}
    found = difflib.get_close_matches(word.lower(), list(lowered), n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(lowered[f] for f in found)}?" if found else ""


# --------------------------------------------------------------------------- config and grid


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """The config a sweep trains with.

    Attributes:
        name: What ``--config`` said (``atari`` or a path).
        path: The resolved YAML file.
        sha256: Hash of its merged content (``_base_`` chain included): the sweep's identity.
        env_id: The config's own ``data.env.id``.
        benchmark: ``atari`` / ``dmc`` / ``craftax`` when the config's env is a task of that
            benchmark (its task list is what ``--tasks all`` means), else ``gym``.
    """

    name: str
    path: Path
    sha256: str
    env_id: str
    benchmark: str


def config_benchmark(env_id: str) -> str:
    """The benchmark whose task list a config of ``env_id`` sweeps (``gym`` when none)."""
    from .benchmarks import BENCHMARKS, FALLBACK
    from .evaluation.scores import canonical_task

    for benchmark in [name for name, b in BENCHMARKS.items() if b.has_tasks]:
        if canonical_task(benchmark, env_id) is not None:
            return benchmark
    return FALLBACK


def _config_hash(path: Path) -> tuple[str, dict]:
    from .entry import load_config_file

    try:
        data = load_config_file(path)
    except (ValueError, FileNotFoundError) as err:
        raise SweepError(f"--config {path}: {err}") from None
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest(), data


def resolve_config(value: str) -> SweepConfig:
    """``--config``: a shipped config's name (``atari``, ``dmc``, ``craftax``, ``suite/cartpole``; see
    ``simulus configs``) or a path to a YAML file.

    Raises:
        SweepError: If neither names a file, or the file is no valid config.
    """
    from .entry import resolve_config as resolve_config_path

    try:  # a file, or a shipped config's name (the same lookup as simulus fit --config)
        path = Path(resolve_config_path(str(Path(value).expanduser())))
    except FileNotFoundError as err:
        raise SweepError(str(err)) from None
    if not path.is_file():
        raise SweepError(f"--config {value!r}: no such file; give a shipped config's name (simulus configs) "
                         "or the path of a YAML file")
    path = path.resolve()
    sha, data = _config_hash(path)
    env = (data.get("data") or {}).get("env") or {}
    env_id = env.get("id") if isinstance(env, dict) else None
    if not env_id:
        from .envs.registry import EnvConfig

        env_id = EnvConfig().id
    return SweepConfig(name=value, path=path, sha256=sha, env_id=str(env_id), benchmark=config_benchmark(str(env_id)))


def _check_env_id(task: str) -> str:
    """A gymnasium / Atari / DMC / Craftax id that ``simulus fit`` can build, as runs name it."""
    import gymnasium as gym

    from .benchmarks import FALLBACK
    from .envs import registry

    try:
        kind = registry.env_kind(task)
    except Exception as err:  # noqa: BLE001 - a maker's import failing names its extra
        raise SweepError(f"task {task!r}: {err}") from None
    if kind == FALLBACK:
        from .envs.smoke import register_smoke_envs

        register_smoke_envs()
        try:
            registry._register_plugin_envs(task)
        except ImportError as err:
            raise SweepError(f"task {task!r}: {err}") from None
        if task not in gym.registry:
            raise SweepError(f"unknown task {task!r}: not a registered gymnasium id, an Atari game, a DMC task or "
                             f"a Craftax id{_close_matches(task, list(gym.registry))}")
    return registry.canonical_env_id(task)


def expand_tasks(requested: Sequence[str], config: SweepConfig) -> list[str]:
    """The sweep's tasks: ``all`` (the benchmark's task list) or names.

    For a benchmark config (its env is an Atari 100K game, a DMC task or Craftax) a name
    must be a task of that benchmark (any spelling: ``breakout``, ``ALE/Breakout-v5``);
    for any other config a task is an environment id ``simulus fit`` can build.

    Raises:
        SweepError: For an empty list, ``all`` on a config with no task list, or an unknown task.
    """
    from .benchmarks import BENCHMARKS, benchmark
    from .evaluation.scores import benchmark_tasks, canonical_task

    spec = benchmark(config.benchmark)
    if not requested:
        raise SweepError("--tasks is empty: give 'all' or task names (e.g. --tasks Breakout Pong)")
    if any(t.lower() == "all" for t in requested):
        if len(requested) > 1:
            raise SweepError(f"--tasks all stands alone (got {' '.join(requested)})")
        if not spec.has_tasks:
            with_tasks = ", ".join(name for name, b in BENCHMARKS.items() if b.has_tasks)
            raise SweepError(f"--tasks all needs a benchmark config ({with_tasks}): {config.name} trains "
                             f"{config.env_id}, which belongs to no benchmark with a task list; name the "
                             "environments instead (e.g. --tasks CartPole-v1 Acrobot-v1)")
        return list(benchmark_tasks(config.benchmark))
    tasks: list[str] = []
    for name in requested:
        if not spec.has_tasks:
            task = _check_env_id(name)
        else:
            task = canonical_task(config.benchmark, name)
            if task is None:
                known = benchmark_tasks(config.benchmark)
                raise SweepError(f"unknown {config.benchmark} task {name!r}{_close_matches(name, known)} (the config "
                                 f"{config.name} trains {spec.title}, whose tasks are "
                                 f"{', '.join(known)}; or --tasks all)")
        if task not in tasks:
            tasks.append(task)
    return tasks


def check_seeds(seeds: Sequence[int] | None) -> list[int]:
    """The sweep's seeds, checked: at least one, no repeats, each a valid ``seed_everything``."""
    if not seeds:
        raise SweepError("--seeds is empty: give at least one seed (e.g. --seeds 0 1 2 3 4)")
    out: list[int] = []
    for seed in seeds:
        if not 0 <= seed < 2**32:
            raise SweepError(f"--seeds: {seed} is no valid seed (0 <= seed < 2**32)")
        if seed in out:
            raise SweepError(f"--seeds: seed {seed} is given twice")
        out.append(seed)
    return out


def check_overrides(overrides: Sequence[str]) -> list[str]:
    """The shared ``simulus fit`` overrides (after ``--``): the sweep sets the config,
    environment, seed, run directory and checkpoint of each run itself."""
    for arg in overrides:
        key = arg.split("=", 1)[0]
        if key in RESERVED_OVERRIDES:
            raise SweepError(f"fit override {arg!r}: the sweep sets {key} for every run itself (--config, --tasks, "
                             "--seeds and --out say what to run; resumes add --ckpt_path last); drop it")
    return list(overrides)


def run_id_of(task: str, seed: int) -> str:
    """A run's id, which is also its directory relative to the sweep: ``<task>/seed_<seed>``."""
    return f"{task.replace('/', '_')}/seed_{seed}"


def fit_args(manifest: dict, run: dict, sweep_dir: Path) -> list[str]:
    """The ``simulus fit`` arguments of ``run`` (``--ckpt_path last`` is added by the job when resuming)."""
    return ["--config", manifest["config"]["path"], *manifest["overrides"], "--data.env.id", run["task"],
            "--seed_everything", str(run["seed"]), "--trainer.default_root_dir", str(sweep_dir / run["run_dir"])]


# --------------------------------------------------------------------------- manifest


def manifest_path(sweep_dir: str | os.PathLike[str]) -> Path:
    return Path(sweep_dir) / MANIFEST_FILENAME


def load_manifest(sweep_dir: str | os.PathLike[str]) -> dict:
    """Read and check ``sweep_dir/sweep.json``.

    Raises:
        SweepError: If it is missing, unreadable, or not a simulus sweep manifest.
    """
    path = manifest_path(sweep_dir)
    if not path.is_file():
        raise SweepError(f"{sweep_dir} holds no {MANIFEST_FILENAME}: not a sweep directory (start a sweep with "
                         f"simulus sweep --config ... --tasks ... --seeds ... --out {sweep_dir})")
    try:
        data = _read_json(path)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SweepError(f"{path}: unreadable or not JSON ({err}); it is left as it is") from None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise SweepError(f"{path}: not a simulus sweep manifest (format {found!r}, expected {MANIFEST_FORMAT!r})")
    for key in ("config", "benchmark", "overrides", "runs"):
        if key not in data:
            raise SweepError(f"{path}: manifest lacks {key!r}")
    return data


@contextlib.contextmanager
def _locked(sweep_dir: Path) -> Iterator[None]:
    """An exclusive lock on the sweep directory for a read-modify-write of the manifest."""
    import fcntl

    sweep_dir.mkdir(parents=True, exist_ok=True)
    with open(sweep_dir / LOCK_FILENAME, "a") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


@contextlib.contextmanager
def local_launcher_lock(sweep_dir: Path) -> Iterator[None]:
    """Held while this process runs local jobs of the sweep: a second local launcher (a
    ``resume`` beside a running ``sweep``) would start the runs still queued here a second time."""
    import fcntl

    sweep_dir.mkdir(parents=True, exist_ok=True)
    with open(sweep_dir / LOCAL_LAUNCHER_LOCK, "a") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(f"another simulus sweep process is running local runs of {sweep_dir} (it holds "
                             f"{sweep_dir / LOCAL_LAUNCHER_LOCK}): wait for it to end, or stop it with Ctrl-C, then "
                             f"simulus sweep resume {sweep_dir}") from None
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def update_manifest(sweep_dir: Path, change: Callable[[dict], None]) -> dict:
    """Apply ``change`` to the manifest under the sweep's lock and write it atomically."""
    with _locked(sweep_dir):
        manifest = load_manifest(sweep_dir)
        change(manifest)
        manifest["updated"] = _now()
        write_json_atomic(manifest_path(sweep_dir), manifest)
    return manifest


def _runs_by_id(manifest: dict) -> dict[str, dict]:
    return {run["id"]: run for run in manifest["runs"]}


def check_compatible(manifest: dict, config: SweepConfig, overrides: Sequence[str], sweep_dir: Path) -> None:
    """A sweep directory holds one config with one set of overrides: refuse another."""
    theirs = manifest["config"]
    if theirs.get("sha256") != config.sha256:
        same_file = Path(theirs.get("path", "")) == config.path
        what = ("its content changed since the sweep started" if same_file else
                f"it holds the sweep of another config ({theirs.get('name')}: {theirs.get('path')})")
        raise SweepError(f"{manifest_path(sweep_dir)}: {what}, and this command asks for {config.name} "
                         f"({config.path}). A sweep runs one config: give another --out for this one"
                         + (", or restore the config file" if same_file else
                            f", or --config {theirs.get('path')} to add tasks or seeds to this sweep")
                         + "; nothing was changed")
    if list(manifest["overrides"]) != list(overrides):
        raise SweepError(f"{manifest_path(sweep_dir)}: this sweep's fit overrides are "
                         f"{shlex.join(manifest['overrides']) or '(none)'}, this command gives "
                         f"{shlex.join(overrides) or '(none)'}. A sweep runs one set of overrides: give the same "
                         "ones to add tasks or seeds, or another --out; nothing was changed")


# --------------------------------------------------------------------------- the job


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """What one job runs.

    Attributes:
        run_id: ``<task>/seed_<seed>``.
        run_dir: The run directory (absolute; ``trainer.default_root_dir``).
        fit_args: ``simulus fit`` arguments (without ``--ckpt_path``).
        cwd: Working directory of ``simulus fit`` (where the sweep was started).
        stop_timeout_s: How long a stopped ``simulus fit`` may take to exit before it is killed.
    """

    run_id: str
    run_dir: str
    fit_args: tuple[str, ...]
    cwd: str
    stop_timeout_s: float = 120.0


def read_run_state(run_dir: str | os.PathLike[str]) -> dict | None:
    """A run's ``sweep_run.json`` (None when absent or unreadable)."""
    path = Path(run_dir) / RUN_STATE_FILENAME
    try:
        data = _read_json(path)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def has_checkpoint(run_dir: str | os.PathLike[str]) -> bool:
    """Whether ``run_dir`` holds a checkpoint, which ``--ckpt_path last`` resumes."""
    directory = Path(run_dir) / "checkpoints"
    return directory.is_dir() and any(directory.glob("*.ckpt"))


def _submitit_job_id() -> str | None:
    if not os.environ.get("SUBMITIT_EXECUTOR"):
        return None
    with contextlib.suppress(Exception):
        submitit = import_submitit()

        return str(submitit.JobEnvironment().job_id)
    return None


class SweepJob:
    """One run of a sweep as a submitit job: ``simulus fit`` in a child process.

    Calling it runs the fit (adding ``--ckpt_path last`` when the run directory holds a
    checkpoint) and returns a summary of the finished run; a failed fit raises
    :class:`RunFailedError`. A run that already has its ``results.json`` is not run again.

    Preemption: while the fit runs, SIGTERM, SIGUSR1 and submitit's preemption signal
    stop it with a SIGTERM (it exits 143 with its last epoch checkpoint intact) and
    submitit requeues the job: :meth:`checkpoint` is submitit's checkpointing hook, and
    returns the same job for the requeued run, which resumes from ``last.ckpt``.
    """

    def __init__(self, spec: RunSpec) -> None:
        self.spec = spec
        self._proc: subprocess.Popen | None = None
        self._returncode: int | None = None
        self._stopping = False
        self._submitit_handler: Callable | None = None
        self._state: dict[str, Any] = {}

    # pickled by submitit: only the spec travels
    def __getstate__(self) -> dict[str, Any]:
        return {"spec": self.spec}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["spec"])

    def __repr__(self) -> str:
        return f"SweepJob({self.spec.run_id})"

    # ------------------------------------------------------------------ state file
    @property
    def run_dir(self) -> Path:
        return Path(self.spec.run_dir)

    def _write_state(self, **fields: Any) -> None:
        self._state.update(fields, updated=_now())
        write_json_atomic(self.run_dir / RUN_STATE_FILENAME, self._state)

    # ------------------------------------------------------------------ child process
    def child_env(self, environ: dict[str, str] | None = None) -> dict[str, str]:
        """The child's environment. Inside a SLURM allocation Lightning would pick its
        SLURMEnvironment: its own SIGUSR1 auto-requeue (a second requeue of the job, beside
        submitit's) and SLURM's task count as the process count (one task per job here, so
        several devices per run would not start). The job name ``interactive`` is Lightning's
        documented way to keep its SLURM environment off; Lightning then starts the processes
        of a multi-device run itself."""
        env = dict(os.environ if environ is None else environ)
        env["PYTHONUNBUFFERED"] = "1"
        env[PARENT_PID_ENV] = str(os.getpid())
        if "SLURM_NTASKS" in env:
            env["SLURM_JOB_NAME"] = "interactive"
        return env

    def _reap(self) -> int | None:
        """The child's exit status, or None while it runs. Only ``os.waitpid`` (no Popen lock):
        this is also called from the signal handler, which may interrupt the main loop."""
        if self._returncode is not None or self._proc is None:
            return self._returncode
        try:
            pid, status = os.waitpid(self._proc.pid, os.WNOHANG)
        except ChildProcessError:  # reaped by the main loop this handler interrupted: it has exited
            if self._returncode is None:
                self._returncode = _EXIT_UNKNOWN  # the main loop, resumed, stores the real status
            return self._returncode
        if pid == 0:
            return None
        self._returncode = os.waitstatus_to_exitcode(status)
        self._proc.returncode = self._returncode
        return self._returncode

    def _stop_child(self) -> int | None:
        """SIGTERM the child and wait for it (it stops at once and exits 143); SIGKILL it after
        ``stop_timeout_s``. Returns its exit status."""
        if self._proc is None or self._reap() is not None:
            return self._returncode
        with contextlib.suppress(ProcessLookupError):
            os.kill(self._proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + self.spec.stop_timeout_s
        while self._reap() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if self._reap() is None:
            print(f"simulus sweep: {self.spec.run_id}: simulus fit did not stop within {self.spec.stop_timeout_s:.0f} s "
                  "of SIGTERM: killed (its last checkpoint is intact)", file=sys.stderr, flush=True)
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._proc.pid, signal.SIGKILL)
            while self._reap() is None:
                time.sleep(0.05)
        return self._returncode

    # ------------------------------------------------------------------ signals
    def _install_signal_handlers(self) -> dict[int, Any]:
        """Route SIGTERM, SIGUSR1 and submitit's preemption signal to :meth:`_preempt`."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        try:
            from submitit.core.job_environment import JobEnvironment, SignalHandler

            usr = JobEnvironment._usr_sig()
        except Exception:  # noqa: BLE001 - submitit missing or misconfigured: plain preemption handling
            SignalHandler, usr = None, signal.SIGUSR2
        current = signal.getsignal(usr)
        if SignalHandler is not None and isinstance(getattr(current, "__self__", None), SignalHandler):
            self._submitit_handler = current
        previous = {}
        for sig in dict.fromkeys((signal.SIGTERM, signal.SIGUSR1, usr)):
            previous[sig] = signal.getsignal(sig)
            signal.signal(sig, self._preempt)
        return previous

    @staticmethod
    def _restore_signal_handlers(previous: dict[int, Any]) -> None:
        for sig, handler in previous.items():
            with contextlib.suppress(TypeError, ValueError):
                signal.signal(sig, handler)

    def _preempt(self, signum: int, frame: Any) -> None:
        """A preemption signal: stop the fit at its last checkpoint, then let submitit
        checkpoint (:meth:`checkpoint`) and requeue the job, which exits."""
        if self._stopping:
            return
        self._stopping = True
        name = signal.Signals(signum).name
        self._state.setdefault("preemptions", []).append({"signal": name, "at": _now()})
        print(f"simulus sweep: {self.spec.run_id}: {name}: stopping simulus fit (its last epoch checkpoint stays "
              "intact) to requeue the run", file=sys.stderr, flush=True)
        if self._submitit_handler is None:
            self.checkpoint()
            raise RunPreempted(f"{self.spec.run_id}: stopped by {name} outside a submitit job, so nothing requeues "
                               "it: simulus sweep resume continues it from its last checkpoint")
        try:
            # submitit: calls self.checkpoint(), saves the DelayedSubmission it returns, requeues, exits
            self._submitit_handler(signum, frame)
        except subprocess.CalledProcessError as err:  # scontrol requeue refused
            if not _requeued_by_slurm():
                self._write_state(state="failed", message=f"preempted by {name} and not requeued: {err}")
                raise
            # SLURM requeues the job itself (scontrol requeue, preemption by requeue): the SIGTERM was its
            # own, and a second requeue is refused. The checkpointed submission is saved: exit as submitit does.
            self._write_state(state="preempted", message="requeued by SLURM: resumes from its last checkpoint")
            print(f"simulus sweep: {self.spec.run_id}: SLURM requeued the job itself; it resumes from its last "
                  "checkpoint", file=sys.stderr, flush=True)
            sys.exit(-1)
        except Exception as err:  # not requeued (timed out too many times)
            self._write_state(state="failed", message=f"preempted by {name} and not requeued: {err}")
            raise

    def checkpoint(self, *args: Any, **kwargs: Any):
        """submitit's checkpointing hook (called on preemption or before the time limit):
        stop ``simulus fit`` cleanly and return the job to requeue, which resumes the run
        from its ``last.ckpt``.

        Returns:
            ``submitit.helpers.DelayedSubmission`` of a fresh :class:`SweepJob` for this run.
        """
        from submitit.helpers import DelayedSubmission

        self._stopping = True
        rc = self._stop_child()
        if self._state:
            self._write_state(state="preempted", returncode=rc, child_pid=None,
                              message="preempted: requeued, resumes from its last checkpoint")
        return DelayedSubmission(SweepJob(self.spec), *args, **kwargs)

    # ------------------------------------------------------------------ the run
    def _summary(self, note: str = "") -> dict[str, Any]:
        from .evaluation.results import ResultError, load_result

        summary: dict[str, Any] = {"run_id": self.spec.run_id, "state": "done", "run_dir": self.spec.run_dir}
        try:
            result = load_result(self.run_dir / RESULT_FILENAME)
        except ResultError as err:
            raise RunFailedError(f"{self.spec.run_id}: {err}") from None
        summary.update(final_mean_return=result["final_mean_return"], env_steps=result.get("env_steps"))
        if note:
            summary["note"] = note
        return summary

    def _lock_run(self):
        """An exclusive lock on the run directory for this job's lifetime: two jobs of one run
        (a resume beside a requeue) would train into the same directory."""
        import fcntl

        f = open(self.run_dir / RUN_LOCK_FILENAME, "a")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            other = read_run_state(self.run_dir) or {}
            raise RunFailedError(f"{self.spec.run_id}: another job is running this run (pid {other.get('pid')} on "
                                 f"{other.get('host')}, job {other.get('job_id')}): not started twice") from None
        return f

    def __call__(self) -> dict[str, Any]:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        lock = self._lock_run()  # released when this process exits (also on requeue)
        try:
            return self._run()
        finally:
            lock.close()

    def _run(self) -> dict[str, Any]:
        spec = self.spec
        previous = read_run_state(self.run_dir) or {}
        self._state = {
            "format": RUN_STATE_FORMAT, "run_id": spec.run_id, "state": "running",
            "attempt": int(previous.get("attempt", 0)) + 1, "host": socket.gethostname(), "pid": os.getpid(),
            "job_id": _submitit_job_id(), "started": _now(), "preemptions": list(previous.get("preemptions", [])),
        }
        if (self.run_dir / RESULT_FILENAME).is_file():
            summary = self._summary(note="already finished: not run again")
            self._write_state(state="done", message=summary["note"])
            return summary
        resume = has_checkpoint(self.run_dir)
        args = [*spec.fit_args, *(["--ckpt_path", "last"] if resume else [])]
        cmd = [sys.executable, "-m", "simulus.sweep", CHILD_COMMAND, *args]
        log_path = self.run_dir / FIT_LOG_FILENAME
        self._write_state(resumed=resume, log=str(log_path), child_pid=None, returncode=None, message="")
        previous_handlers = self._install_signal_handlers()
        try:
            with open(log_path, "a", encoding="utf-8") as log:
                log.write(f"\n===== simulus sweep: {spec.run_id}, attempt {self._state['attempt']} on "
                          f"{self._state['host']} (job {self._state['job_id']}), {_now()}\n"
                          f"===== simulus fit {shlex.join(args)}\n")
                log.flush()
                self._proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                              env=self.child_env(), cwd=spec.cwd)
            self._write_state(child_pid=self._proc.pid)
            while (rc := self._reap()) is None:
                time.sleep(0.2)
        except KeyboardInterrupt:
            self._write_state(state="failed", message="interrupted (SIGINT); simulus sweep resume continues it")
            self._stop_child()
            raise
        finally:
            self._restore_signal_handlers(previous_handlers)
        if rc == SIGTERM_EXIT and not self._stopping:
            # a SIGTERM reached simulus fit itself (a scheduler signals every process of a job): a preemption
            self._preempt(signal.SIGTERM, None)
        if rc == 0 and (self.run_dir / RESULT_FILENAME).is_file():
            summary = self._summary()
            self._write_state(state="done", returncode=0, child_pid=None, message="")
            return summary
        if rc == 0:
            reason = ("exited 0 but wrote no results.json: the config needs an EvaluationCallback with "
                      "final_episodes > 0 for the sweep to score the run")
        else:
            reason = _describe_exit(rc)
        last = next((line for line in reversed(_tail(log_path).splitlines()) if line.strip()), "")
        self._write_state(state="failed", returncode=rc, child_pid=None, message=f"simulus fit {reason}"
                          + (f": {last.strip()[:200]}" if rc > 0 and last else ""))
        raise RunFailedError(f"{spec.run_id}: simulus fit {reason}; see {log_path}\n{_tail(log_path)}")


def _requeued_by_slurm() -> bool:
    """Whether SLURM has requeued this job (array task) since it started: its restart count
    (``scontrol show job``) is above the one this attempt started with (``SLURM_RESTART_COUNT``)."""
    job = os.environ.get("SLURM_ARRAY_JOB_ID")
    job = f"{job}_{os.environ['SLURM_ARRAY_TASK_ID']}" if job and "SLURM_ARRAY_TASK_ID" in os.environ else \
        os.environ.get("SLURM_JOB_ID")
    if not job or shutil.which("scontrol") is None:
        return False
    try:
        text = subprocess.run(["scontrol", "show", "job", "--oneliner", job], capture_output=True, text=True,
                              timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return False
    fields = dict(word.split("=", 1) for word in text.split() if "=" in word)
    restarts = fields.get("Restarts", "")
    started_with = os.environ.get("SLURM_RESTART_COUNT", "0")
    return restarts.isdigit() and started_with.isdigit() and int(restarts) > int(started_with)


def _die_with_parent() -> None:
    """Linux: SIGTERM this process when its parent (the job) dies, so no fit outlives its job."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(Exception):
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG


def _fit_child(argv: list[str]) -> None:
    """``simulus fit ARGV`` as a sweep job's child: it dies with its job (SIGTERM), and ignores
    the preemption signals SLURM may send every process of a job (SIGUSR1/2) unless ``simulus
    fit`` handles them itself: the job stops it with a SIGTERM once it has decided to requeue,
    and a fit that stops itself (exit 143) is requeued the same way."""
    _die_with_parent()
    parent = os.environ.get(PARENT_PID_ENV)
    if parent and parent.isdigit() and os.getppid() != int(parent):
        sys.stderr.write("simulus sweep: the job that started this fit is gone; not starting\n")
        raise SystemExit(SIGTERM_EXIT)
    for sig in (signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(sig, signal.SIG_IGN)
    sys.argv = ["simulus", "fit", *argv]
    from .cli import main as cli_main

    cli_main()


# --------------------------------------------------------------------------- observing runs


@dataclasses.dataclass
class RunStatus:
    """What ``simulus sweep status`` shows of one run.

    Attributes:
        state: pending / running / done / failed.
        live: Whether a job of the run is queued or running (resume leaves it alone).
        env_steps: Env steps reached (results.json when done, else the last checkpoint).
        score: The final mean return when done.
        attempts: How many times a job started the run.
        note: Why a run failed, or where it stands.
    """

    run_id: str
    task: str
    seed: int
    state: str
    live: bool = False
    env_steps: int | None = None
    score: float | None = None
    attempts: int = 0
    job_id: str | None = None
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def checkpoint_env_steps(run_dir: Path) -> int | None:
    """Env steps of a run's newest checkpoint (memory-mapped: the weights are not read)."""
    directory = run_dir / "checkpoints"
    if not directory.is_dir():
        return None
    last = directory / "last.ckpt"
    files = [last] if last.exists() else sorted(directory.glob("*.ckpt"), key=lambda p: p.stat().st_mtime)[-1:]
    if not files:
        return None
    try:
        import torch

        state = torch.load(files[0], map_location="cpu", weights_only=True, mmap=True)
        return int(state["ReplayDataModule"]["env_steps"])
    except Exception:  # noqa: BLE001 - a checkpoint being written or damaged: no number
        return None


def _slurm_states(job_ids: Sequence[str]) -> dict[str, str]:
    """``queued`` / ``running`` / ``ended`` of SLURM jobs: from sacct, and for the jobs it does not
    know, from squeue ({} when neither is here)."""
    if not job_ids:
        return {}
    out = _sacct_states(job_ids) if shutil.which("sacct") else {}
    missing = [job_id for job_id in job_ids if job_id not in out]
    if missing and shutil.which("squeue"):
        out.update(_squeue_states(missing))
    return out


def _sacct_states(job_ids: Sequence[str]) -> dict[str, str]:
    """sacct's answer, read by submitit's parser (array ranges such as ``12_[0-3]`` included). A
    cluster without an accounting database (``AccountingStorageType=accounting_storage/none``) has
    sacct but no answer (it exits 1): {} then, without the error on stderr, and squeue answers."""
    from submitit.slurm.slurm import SlurmInfoWatcher

    watcher = SlurmInfoWatcher(delay_s=0)
    for job_id in job_ids:
        watcher.register_job(job_id)
    command = watcher._make_command()
    try:
        output = subprocess.check_output(command, stderr=subprocess.PIPE, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return {}
    info = watcher.read_info(output)
    out = {}
    for job_id in job_ids:
        words = str(info.get(job_id, {}).get("State", "")).split()  # "CANCELLED by 123" -> CANCELLED
        raw = words[0].upper() if words else ""
        if raw and raw != "UNKNOWN":
            out[job_id] = _SLURM_LIVE.get(raw, "ended")
    return out


def _squeue_states(job_ids: Sequence[str]) -> dict[str, str]:
    """squeue's answer (every state, array tasks one a line) for the jobs slurmctld still holds
    (ended ones for ``MinJobAge``, 300 s by default); a job it has forgotten is not answered."""
    arrays = sorted({job_id.split("_")[0] for job_id in job_ids})
    cmd = ["squeue", "--noheader", "--array", "--states=all", "--format=%i|%T", f"--jobs={','.join(arrays)}"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return {}
    found = {}
    for line in proc.stdout.splitlines():  # rc 1 when it knows none of the jobs: nothing is found
        job_id, _, raw = line.strip().partition("|")
        if job_id and raw:
            found[job_id] = _SLURM_LIVE.get(raw.strip().upper(), "ended")
    return {job_id: found[job_id] for job_id in job_ids if job_id in found}


def _scheduler_states(manifest: dict) -> dict[str, str]:
    """run id -> ``queued`` / ``running`` / ``ended`` of its latest job, where known."""
    host = socket.gethostname()
    out: dict[str, str] = {}
    slurm: dict[str, str] = {}
    for run in manifest["runs"]:
        job_id, launcher = run.get("job_id"), run.get("launcher")
        if not job_id:
            continue
        if launcher == "local" and run.get("host") == host:
            out[run["id"]] = "running" if _pid_alive(int(job_id)) else "ended"
        elif launcher == "slurm":
            slurm[run["id"]] = str(job_id)
    states = _slurm_states(sorted(set(slurm.values())))
    for run_id, job_id in slurm.items():
        if job_id in states:
            out[run_id] = states[job_id]
    return out


def _submitit_log(run: dict) -> str | None:
    folder, job_id = run.get("folder"), run.get("job_id")
    if not folder or not job_id:
        return None
    with contextlib.suppress(Exception):
        from submitit.core.utils import JobPaths

        return str(JobPaths(folder, job_id=str(job_id), task_id=0).stderr)
    return None


def observe_run(sweep_dir: Path, run: dict, scheduler: str | None) -> RunStatus:
    """Where one run stands, from its files (results.json, sweep_run.json, checkpoints) and
    its job's state (``scheduler``: queued / running / ended, None when unknown)."""
    from .evaluation.results import ResultError, load_result

    run_dir = sweep_dir / run["run_dir"]
    status = RunStatus(run_id=run["id"], task=run["task"], seed=int(run["seed"]), state="pending",
                       job_id=run.get("job_id"))
    rstate = read_run_state(run_dir) or {}
    status.attempts = int(rstate.get("attempt", 0))
    result_file = run_dir / RESULT_FILENAME
    if result_file.is_file():
        try:
            result = load_result(result_file)
        except ResultError as err:
            status.state, status.note = "failed", str(err)
        else:
            status.state, status.score = "done", float(result["final_mean_return"])
            status.env_steps = result.get("env_steps")
            return status
    status.env_steps = checkpoint_env_steps(run_dir)
    state = rstate.get("state")
    requeues = len(rstate.get("preemptions", []))
    if state == "running":
        if rstate.get("host") == socket.gethostname():
            alive = _pid_alive(rstate.get("pid"))
        else:
            alive = scheduler in ("queued", "running") if scheduler else True
        if alive:
            status.state, status.live = "running", True
            status.note = f"attempt {status.attempts}" + (f", requeued {requeues}x" if requeues else "")
            return status
        if scheduler in ("queued", "running"):
            status.state, status.live, status.note = "pending", True, "requeued"
            return status
        status.state = "failed"
        status.note = "its job ended without a result (killed: out of memory, node failure, SIGKILL?)"
        return status
    if scheduler in ("queued", "running"):
        status.live = True
        status.state = "running" if scheduler == "running" else "pending"
        status.note = ("requeued after preemption" if state == "preempted" else
                       "job started" if scheduler == "running" else f"queued (job {status.job_id})")
        return status
    if status.state == "failed":  # an unreadable results.json
        return status
    if state == "failed":
        status.state, status.note = "failed", str(rstate.get("message") or "failed")
    elif state == "preempted":
        status.state, status.note = "pending", "preempted and not requeued: resume continues it from its checkpoint"
    elif state == "done":
        status.state, status.note = "failed", "marked done but its results.json is missing"
    elif status.job_id and scheduler == "ended":
        log = _submitit_log(run)
        status.state = "failed"
        status.note = "its job ended before the run started" + (f"; see {log}" if log else "")
    else:
        status.note = "not submitted yet" if not status.job_id else "not started"
    return status


def observe_runs(sweep_dir: Path, manifest: dict) -> list[RunStatus]:
    """The status of every run of the sweep, in manifest order."""
    scheduler = _scheduler_states(manifest)
    return [observe_run(sweep_dir, run, scheduler.get(run["id"])) for run in manifest["runs"]]


def _record(sweep_dir: Path, statuses: Sequence[RunStatus]) -> None:
    """Write the observed states into the manifest (best effort: a read-only sweep stays as it is)."""
    by_id = {s.run_id: s for s in statuses}

    def change(manifest: dict) -> None:
        for run in manifest["runs"]:
            s = by_id.get(run["id"])
            if s is not None:
                run.update(state=s.state, env_steps=s.env_steps, final_mean_return=s.score, note=s.note)

    with contextlib.suppress(OSError):
        update_manifest(sweep_dir, change)


# --------------------------------------------------------------------------- tables


def _grid_text(manifest: dict) -> str:
    runs = manifest["runs"]
    tasks = list(dict.fromkeys(r["task"] for r in runs))
    seeds = sorted({int(r["seed"]) for r in runs})
    if len(runs) == len(tasks) * len(seeds):
        return f"{len(tasks)} task(s) x {len(seeds)} seed(s) = {len(runs)} runs"
    return f"{len(runs)} runs over {len(tasks)} task(s)"


def _table(rows: list[list[str]], right: set[int]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for row in rows:
        cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths))]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def status_table(manifest: dict, statuses: Sequence[RunStatus]) -> str:
    """The status table: one row per run, then the counts."""
    from .benchmarks import benchmark as benchmark_record
    from .evaluation.scores import normalize_score

    benchmark = manifest["benchmark"]
    normalised = benchmark_record(benchmark).normalised
    header = ["run", "state", "env steps", "score"] + (["normalised"] if normalised else []) + \
        ["attempts", "job", "note"]
    rows = [header]
    for s in statuses:
        row = [s.run_id, s.state, "-" if s.env_steps is None else str(s.env_steps),
               "-" if s.score is None else f"{s.score:.2f}"]
        if normalised:
            row.append("-" if s.score is None else f"{normalize_score(benchmark, s.task, s.score):.3f}")
        row += [str(s.attempts), str(s.job_id or "-"), s.note]
        rows.append(row)
    counts = {state: sum(s.state == state for s in statuses) for state in STATES}
    summary = f"{len(statuses)} runs: " + ", ".join(f"{counts[s]} {s}" for s in ("done", "running", "pending", "failed"))
    return _table(rows, right={2, 3, 4, 5} if normalised else {2, 3, 4}) + "\n" + summary


def _header(sweep_dir: Path, manifest: dict) -> str:
    cfg = manifest["config"]
    launcher = manifest.get("launcher", {}).get("kind", "?")
    overrides = shlex.join(manifest["overrides"]) if manifest["overrides"] else "none"
    return (f"sweep {sweep_dir}: config {cfg['name']} ({cfg['path']}), benchmark {manifest['benchmark']}, "
            f"{_grid_text(manifest)}, launcher {launcher}; fit overrides: {overrides}")


# --------------------------------------------------------------------------- launchers


def _visible_gpus() -> list[int]:
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None:
        ids = [v.strip() for v in visible.split(",") if v.strip()]
        if all(v.isdigit() for v in ids):
            return [int(v) for v in ids]
        raise SweepError(f"CUDA_VISIBLE_DEVICES={visible!r} does not list GPU numbers: give them with --local.gpus")
    try:
        import torch

        return list(range(torch.cuda.device_count()))
    except Exception:  # noqa: BLE001
        return []


def _record_submission(sweep_dir: Path, run_id: str, job_id: str, launcher: str, folder: Path) -> None:
    def change(manifest: dict) -> None:
        run = _runs_by_id(manifest)[run_id]
        entry = {"job_id": job_id, "launcher": launcher, "host": socket.gethostname(), "folder": str(folder),
                 "at": _now()}
        run.setdefault("submissions", []).append(entry)
        run.update(job_id=job_id, launcher=launcher, host=entry["host"], folder=str(folder), state="pending")

    update_manifest(sweep_dir, change)


def _specs(sweep_dir: Path, manifest: dict, runs: Sequence[dict]) -> list[RunSpec]:
    cwd = manifest.get("cwd") if manifest.get("cwd") and Path(manifest["cwd"]).is_dir() else os.getcwd()
    return [RunSpec(run_id=r["id"], run_dir=str(sweep_dir / r["run_dir"]), fit_args=tuple(fit_args(manifest, r, sweep_dir)),
                    cwd=str(cwd)) for r in runs]


def launch_local(sweep_dir: Path, manifest: dict, runs: Sequence[dict], settings: dict,
                 out: Callable[[str], None] = print) -> list[RunStatus]:
    """Run ``runs`` on this machine through submitit's local executor, at most
    ``settings['parallelism']`` at a time (one GPU each, round robin, when there are GPUs);
    blocks until they end and returns their statuses. Ctrl-C stops them (resumable)."""
    submitit = import_submitit()

    parallelism = max(1, int(settings.get("parallelism") or 1))
    gpus = settings.get("gpus")
    gpus = _visible_gpus() if gpus is None else [int(g) for g in gpus]
    folder = sweep_dir / SUBMITIT_DIRNAME / f"local-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}" / "%j"
    executor = submitit.LocalExecutor(folder=folder, max_num_timeout=int(settings.get("max_num_timeout", 3)))
    executor.update_parameters(timeout_min=LOCAL_TIMEOUT_MIN)
    queue = deque(zip(runs, _specs(sweep_dir, manifest, runs)))
    active: dict[str, tuple[Any, int | None]] = {}
    use: dict[int, int] = {g: 0 for g in gpus}
    t0 = time.monotonic()
    say = lambda text: out(f"[{time.monotonic() - t0:6.0f}s] {text}")  # noqa: E731
    finished: dict[str, RunStatus] = {}
    say(f"running {len(queue)} run(s) on {socket.gethostname()}, {parallelism} at a time"
        + (f", GPUs {gpus}" if gpus else ", no GPU"))
    try:
        while queue or active:
            while queue and len(active) < parallelism:
                run, spec = queue.popleft()
                gpu = min(use, key=lambda g: (use[g], g)) if use else None
                executor.update_parameters(gpus_per_node=0 if gpu is None else 1,
                                           visible_gpus=() if gpu is None else (gpu,))
                job = executor.submit(SweepJob(spec))
                if gpu is not None:
                    use[gpu] += 1
                active[run["id"]] = (job, gpu)
                _record_submission(sweep_dir, run["id"], str(job.job_id), "local", folder)
                say(f"started  {run['id']} (local job {job.job_id}" + (f", GPU {gpu})" if gpu is not None else ")"))
            time.sleep(0.5)
            for run_id, (job, gpu) in list(active.items()):
                if not job.done():
                    continue
                del active[run_id]
                if gpu is not None:
                    use[gpu] -= 1
                current = load_manifest(sweep_dir)
                status = observe_run(sweep_dir, _runs_by_id(current)[run_id], "ended")
                finished[run_id] = status
                _record(sweep_dir, [status])
                if status.state == "done":
                    say(f"done     {run_id}: score {status.score:.2f} after {status.env_steps} env steps"
                        + (f" ({status.attempts} attempts)" if status.attempts > 1 else ""))
                else:
                    say(f"{status.state:<8} {run_id}: {status.note}")
    except KeyboardInterrupt:
        say(f"interrupted: stopping {len(active)} running run(s)")
        for job, _ in active.values():
            with contextlib.suppress(Exception):
                job.cancel(check=False)
        deadline = time.monotonic() + 60
        while any(not job.done() for job, _ in active.values()) and time.monotonic() < deadline:
            time.sleep(0.5)
        raise
    return [finished[r["id"]] for r in runs]


BATCH_SIGNAL_FORWARDING = [
    "# simulus sweep: the batch shell passes the signals sent to it (scancel --batch, a B: --signal) on to the",
    "# job step and waits for the step. A shell runs no trap while a command runs in front of it, and a",
    "# signal it does not trap ends it, and with it the job, before the run can checkpoint and requeue.",
    "srun() {",
    "  command srun \"$@\" &",
    "  local step=$!",
    "  trap 'kill -s USR1 '\"$step\" USR1; trap 'kill -s USR2 '\"$step\" USR2; trap 'kill -s TERM '\"$step\" TERM",
    "  while kill -0 \"$step\" 2>/dev/null; do wait \"$step\"; done",
    "  wait \"$step\"",
    "}",
]
"""Setup lines of every sbatch script: submitit's last line, ``srun ... python -m submitit.core._submit``,
runs the step through this function."""


def _slurm_parameters(settings: dict, sweep_dir: Path) -> dict[str, Any]:
    params: dict[str, Any] = {
        "job_name": settings.get("job_name") or f"simulus-{sweep_dir.name}",
        "time": int(settings["timeout_min"]),
        "nodes": 1,
        "ntasks_per_node": 1,
        "signal_delay_s": int(settings["signal_delay_s"]),
    }
    for key in ("partition", "gpus_per_node", "cpus_per_task", "account", "qos", "constraint", "array_parallelism"):
        if settings.get(key) is not None:
            params[key] = settings[key]
    if settings.get("mem_gb") is not None:
        mem = float(settings["mem_gb"])
        params["mem"] = f"{int(mem)}GB" if mem == int(mem) else f"{int(mem * 1024)}MB"
    params["setup"] = [*BATCH_SIGNAL_FORWARDING, *(settings.get("setup") or [])]
    if settings.get("additional"):
        params["additional_parameters"] = dict(settings["additional"])
    return params


def slurm_executor(sweep_dir: Path, settings: dict):
    """A ``submitit.SlurmExecutor`` with the sweep's ``--slurm.*`` settings (one node, one task
    per run; submitit's preemption signal ``signal_delay_s`` before the time limit)."""
    submitit = import_submitit()

    try:
        executor = submitit.SlurmExecutor(folder=sweep_dir / SUBMITIT_DIRNAME / "%j",
                                          max_num_timeout=int(settings["max_num_timeout"]))
    except RuntimeError as err:
        raise SweepError(f"--launcher slurm: {err} Run the sweep on a machine with SLURM's srun and sbatch (a "
                         "login node), or use --launcher local") from None
    try:
        executor.update_parameters(**_slurm_parameters(settings, sweep_dir))
    except ValueError as err:
        raise SweepError(f"--slurm settings rejected by submitit: {err}") from None
    return executor


_SLURM_OPTION_WORDS = (  # (words of sbatch's error, the --slurm.* setting it is about)
    (("partition",), "partition"), (("account", "association"), "account"), (("qos",), "qos"),
    (("feature", "constraint"), "constraint"), (("gres", "gpu"), "gpus_per_node"), (("memory",), "mem_gb"),
    (("time limit",), "timeout_min"), (("cpu", "processor"), "cpus_per_task"), (("array",), "array_parallelism"),
)
_SLURM_LIMIT_SETTINGS = ("partition", "account", "qos", "timeout_min", "cpus_per_task", "mem_gb", "gpus_per_node",
                         "constraint")


def _sbatch_refusal(err: BaseException | str, settings: dict, after: str) -> str:
    """One paragraph: what sbatch said, the ``--slurm.*`` setting(s) it refused, what happened."""
    text = str(err)
    said = [line.split("error:", 1)[1].strip() for line in text.splitlines() if "error:" in line]
    said = list(dict.fromkeys(s for s in said if s)) or [" ".join(text.split())[-300:]]
    lowered = " ".join(said).lower()

    def shown(key: str) -> str:
        value = settings.get(key)
        return f"--slurm.{key} {value}" if value is not None else f"--slurm.{key} (not given: the cluster's default)"

    named = [key for words, key in _SLURM_OPTION_WORDS if any(w in lowered for w in words)]
    if "partition configuration" in lowered or "account/partition" in lowered:
        # AllowAccounts / DenyAccounts / AllowQos, or a partition limit: any setting the job gives
        named = ["partition", *[k for k in _SLURM_LIMIT_SETTINGS[1:]
                                if settings.get(k) is not None and settings.get(k) != SLURM_DEFAULTS.get(k)]]
    named = list(dict.fromkeys(named))
    if named:
        what = (f"SLURM refuses {shown(named[0])}" if len(named) == 1 else
                f"SLURM refuses one of {', '.join(shown(k) for k in named)}")
        hint = (" (sinfo lists the partitions, sacctmgr show associations user=$USER the accounts and QOS you may "
                "use); fix it on the command line")
    else:
        what, hint = "SLURM refuses the job's settings", " (see the --slurm.* options: simulus sweep --help)"
    return f"sbatch refused the job array: {'; '.join(said)}. {what}{hint}. {after}"


def check_slurm_submission(executor, n_runs: int, settings: dict) -> None:
    """``sbatch --test-only`` of the sweep's job array (a script with its ``#SBATCH`` lines that
    runs nothing), in a temporary directory: an unknown partition, a time limit above the
    partition's, a job the cluster could never run fails here, before anything is written.

    Raises:
        SweepError: sbatch's answer and the ``--slurm.*`` setting it refused.
    """
    import tempfile

    from submitit.slurm.slurm import _make_sbatch_string

    if shutil.which("sbatch") is None:  # the submission itself says why
        return
    parameters = {k: v for k, v in executor.parameters.items() if k != "map_count"}
    with tempfile.TemporaryDirectory(prefix="simulus-sbatch-") as tmp:
        text = _make_sbatch_string(command="true", folder=tmp, map_count=n_runs if n_runs > 1 else None, **parameters)
        script = Path(tmp) / "test-only.sh"
        script.write_text(text)
        try:
            proc = subprocess.run(["sbatch", "--test-only", str(script)], capture_output=True, text=True,
                                  timeout=120, cwd=tmp)
        except (OSError, subprocess.SubprocessError) as err:
            raise SweepError(f"--launcher slurm: sbatch --test-only could not run ({err}); nothing was "
                             "submitted or written") from None
    if proc.returncode != 0:
        raise SweepError(_sbatch_refusal(proc.stderr or proc.stdout, settings,
                                         "Nothing was submitted or written."))


def launch_slurm(sweep_dir: Path, manifest: dict, runs: Sequence[dict], settings: dict, executor=None,
                 out: Callable[[str], None] = print, on_refusal: Callable[[], str] | None = None) -> list[str]:
    """Submit ``runs`` as one SLURM job array; returns the job ids (``<array>_<index>``).
    ``on_refusal``: called when sbatch refuses the array (it undoes what the command wrote);
    what it returns ends the error message."""
    executor = executor or slurm_executor(sweep_dir, settings)
    specs = _specs(sweep_dir, manifest, runs)
    try:
        jobs = executor.submit_array([SweepJob(spec) for spec in specs])
    except Exception as err:  # noqa: BLE001 - sbatch's own message says why
        after = (on_refusal() if on_refusal is not None else
                 f"The runs stay pending in {manifest_path(sweep_dir)}: simulus sweep resume {sweep_dir} submits them")
        raise SweepError(_sbatch_refusal(err, settings, after)) from None
    folder = sweep_dir / SUBMITIT_DIRNAME / "%j"
    for run, job in zip(runs, jobs):
        _record_submission(sweep_dir, run["id"], str(job.job_id), "slurm", folder)
    ids = [str(job.job_id) for job in jobs]
    array = ids[0].split("_")[0] if ids else "?"
    out(f"submitted {len(ids)} run(s) to SLURM as job {'array ' if len(ids) > 1 else ''}{array}"
        + (f" ({ids[0]} .. {ids[-1]})" if len(ids) > 1 else "") + f"; logs in {sweep_dir / SUBMITIT_DIRNAME}")
    return ids


def _launcher_settings(manifest_launcher: dict | None, args: argparse.Namespace) -> dict:
    """The launcher settings: the manifest's (resume) or the defaults, with the command line on top."""
    stored = dict(manifest_launcher or {})
    kind = args.launcher or stored.get("kind") or ("slurm" if shutil.which("sbatch") else "local")
    slurm = {**SLURM_DEFAULTS, **stored.get("slurm", {})}
    local = {**LOCAL_DEFAULTS, **stored.get("local", {})}
    for key in SLURM_DEFAULTS:
        value = getattr(args, f"slurm_{key}", None)
        if value is not None:
            slurm[key] = value
    if getattr(args, "slurm_additional", None):
        extra = {}
        for item in args.slurm_additional:
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise SweepError(f"--slurm.additional {item!r}: give KEY=VALUE (an sbatch option, e.g. mail-type=END)")
            extra[key] = value
        slurm["additional"] = extra
    if getattr(args, "parallelism", None) is not None:
        if args.parallelism < 1:
            raise SweepError(f"--parallelism {args.parallelism}: at least 1 run at a time")
        local["parallelism"] = args.parallelism
    if getattr(args, "local_gpus", None) is not None:
        local["gpus"] = [] if args.local_gpus == ["none"] else [int(g) for g in args.local_gpus]
    return {"kind": kind, "slurm": slurm, "local": local}


def _launch(sweep_dir: Path, manifest: dict, runs: list[dict], launcher: dict, executor=None,
            locked: bool = False, on_refusal: Callable[[], str] | None = None) -> int:
    """Submit ``runs`` with ``launcher``; for the local launcher, wait and show the status table
    (``locked``: the caller holds :func:`local_launcher_lock`; ``on_refusal``: see :func:`launch_slurm`)."""
    if launcher["kind"] == "slurm":
        launch_slurm(sweep_dir, manifest, runs, launcher["slurm"], executor=executor, on_refusal=on_refusal)
        print(f"follow it with: simulus sweep status {sweep_dir}")
        return 0
    try:
        with contextlib.ExitStack() as stack:
            if not locked:
                stack.enter_context(local_launcher_lock(sweep_dir))
            launch_local(sweep_dir, manifest, runs, launcher["local"])
    except KeyboardInterrupt:
        print(f"interrupted: simulus sweep resume {sweep_dir} continues the runs that are not done")
        return 130
    manifest = load_manifest(sweep_dir)
    statuses = observe_runs(sweep_dir, manifest)
    _record(sweep_dir, statuses)
    print(_header(sweep_dir, manifest))
    print(status_table(manifest, statuses))
    ids = {r["id"] for r in runs}
    failed = [s for s in statuses if s.run_id in ids and s.state != "done"]
    if failed:
        print(f"{len(failed)} run(s) not done: simulus sweep resume {sweep_dir} resubmits them from their last checkpoints")
    return 1 if failed else 0


def _validate_fit(manifest: dict, run: dict, sweep_dir: Path) -> None:
    """``simulus fit ... --print_config`` for one run: a typo in an override fails here,
    before any job is submitted."""
    cmd = [sys.executable, "-m", "simulus.cli", "fit", *fit_args(manifest, run, sweep_dir), "--print_config"]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, cwd=manifest["cwd"])
    except subprocess.TimeoutExpired:
        raise SweepError("simulus fit --print_config took more than 300 s on the sweep's arguments; "
                         "pass --no-check to skip this check") from None
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines()
        errors = [line for line in lines if "error:" in line.lower() or "Error" in line]
        err = "\n".join(errors[-6:] if errors else lines[-12:])
        raise SweepError(f"simulus fit rejects the sweep's arguments (checked on {run['id']} with --print_config; "
                         f"nothing was submitted):\n{err}")


# --------------------------------------------------------------------------- commands


def cmd_create(args: argparse.Namespace, overrides: list[str]) -> int:
    """``simulus sweep --config ... --tasks ... --seeds ... --out DIR``: create or extend a sweep and launch it."""
    sweep_dir = Path(args.out).expanduser().absolute()
    overrides = check_overrides(overrides)
    seeds = check_seeds(args.seeds)
    config = resolve_config(args.config)
    tasks = expand_tasks(args.tasks, config)
    existing: dict | None = None
    if manifest_path(sweep_dir).exists():
        existing = load_manifest(sweep_dir)
        check_compatible(existing, config, overrides, sweep_dir)
    elif sweep_dir.exists() and (not sweep_dir.is_dir() or any(sweep_dir.iterdir())):
        raise SweepError(f"--out {sweep_dir} exists and is not an empty directory, and holds no {MANIFEST_FILENAME}: "
                         "not a sweep; give a new or empty directory (nothing was changed)")
    known = _runs_by_id(existing) if existing else {}
    new_runs = []
    for task in tasks:
        for seed in seeds:
            run_id = run_id_of(task, seed)
            if run_id in known:
                continue
            run_dir = sweep_dir / run_id
            if run_dir.exists() and any(run_dir.iterdir()):
                raise SweepError(f"run directory {run_dir} already holds files but is not a run of this sweep: "
                                 "move it away or give another --out (nothing was changed)")
            new_runs.append({"id": run_id, "task": task, "seed": seed, "run_dir": run_id, "state": "pending",
                             "job_id": None, "submissions": []})
    if not new_runs:
        raise SweepError(f"every requested run is already in the sweep {sweep_dir} ({len(tasks) * len(seeds)} of "
                         f"{len(known)}); nothing was added: simulus sweep status {sweep_dir} shows them, simulus "
                         f"sweep resume {sweep_dir} resubmits those not done")
    launcher = _launcher_settings(existing.get("launcher") if existing else None, args)
    manifest = existing or {
        "format": MANIFEST_FORMAT, "created": _now(), "cwd": os.getcwd(),
        "config": {"name": config.name, "path": str(config.path), "sha256": config.sha256, "env_id": config.env_id},
        "benchmark": config.benchmark, "overrides": overrides, "launcher": launcher, "runs": [], "history": [],
    }
    manifest.setdefault("cwd", os.getcwd())
    draft = {**manifest, "config": {**manifest["config"], "path": str(config.path)}}
    for run in new_runs:
        run["overrides"] = fit_args(draft, run, sweep_dir)
    if args.dry_run:
        print(f"dry run: would {'add to' if existing else 'create'} the sweep {sweep_dir} ({config.name}, "
              f"benchmark {config.benchmark}): {len(new_runs)} new run(s), launcher {launcher['kind']}")
        for run in new_runs:
            print(f"  {run['id']}: simulus fit {shlex.join(run['overrides'])}")
        return 0
    executor = slurm_executor(sweep_dir, launcher["slurm"]) if launcher["kind"] == "slurm" else None
    if executor is not None:
        check_slurm_submission(executor, len(new_runs), launcher["slurm"])
    if not args.no_check:
        _validate_fit(draft, new_runs[0], sweep_dir)
    entry = {"command": "sweep", "at": _now(), "added": [r["id"] for r in new_runs], "launcher": launcher["kind"],
             "argv": list(getattr(args, "_argv", []))}
    undo = _undo_new_runs(sweep_dir, existing, [r["id"] for r in new_runs]) if executor is not None else None
    with contextlib.ExitStack() as stack:
        if launcher["kind"] == "local":
            stack.enter_context(local_launcher_lock(sweep_dir))
        manifest = _write_new_runs(sweep_dir, manifest, existing, new_runs, entry, config, overrides, launcher)
        return _launch(sweep_dir, manifest, new_runs, launcher, executor=executor, locked=True, on_refusal=undo)


def _undo_new_runs(sweep_dir: Path, existing: dict | None, run_ids: list[str]) -> Callable[[], str]:
    """What undoes a sweep command whose job array sbatch refused (an account SLURM refuses passes
    ``sbatch --test-only``): a new sweep's directory goes (it was absent or empty), an extended
    sweep loses the runs and the files this command added."""
    created = not sweep_dir.exists()
    before = set((sweep_dir / SUBMITIT_DIRNAME).rglob("*"))

    def undo() -> str:
        if existing is None:
            if created:
                shutil.rmtree(sweep_dir, ignore_errors=True)
            else:
                for path in sorted(set(sweep_dir.iterdir())):
                    shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
            return f"Nothing was submitted, and {sweep_dir} was removed again."

        def change(m: dict) -> None:
            m["runs"] = [r for r in m["runs"] if r["id"] not in run_ids]
            if m.get("history") and m["history"][-1].get("added") == run_ids:
                m["history"].pop()

        update_manifest(sweep_dir, change)
        for path in sorted(set((sweep_dir / SUBMITIT_DIRNAME).rglob("*")) - before, reverse=True):
            with contextlib.suppress(OSError):
                path.rmdir() if path.is_dir() and not path.is_symlink() else path.unlink()
        return f"Nothing was submitted, and the runs this command added to {manifest_path(sweep_dir)} were taken out again."

    return undo


def _write_new_runs(sweep_dir: Path, manifest: dict, existing: dict | None, new_runs: list[dict], entry: dict,
                    config: SweepConfig, overrides: list[str], launcher: dict) -> dict:
    """Create the manifest, or append ``new_runs`` to it (under the sweep's lock)."""
    if existing is None:
        manifest["runs"], manifest["history"] = new_runs, [entry]
        sweep_dir.mkdir(parents=True, exist_ok=True)
        with _locked(sweep_dir):
            if manifest_path(sweep_dir).exists():
                raise SweepError(f"another command created {manifest_path(sweep_dir)} meanwhile; run this one again")
            write_json_atomic(manifest_path(sweep_dir), manifest)
    else:
        def change(m: dict) -> None:
            check_compatible(m, config, overrides, sweep_dir)
            ids = _runs_by_id(m)
            clash = [r["id"] for r in new_runs if r["id"] in ids]
            if clash:
                raise SweepError(f"another command added {', '.join(clash)} meanwhile; run this one again")
            m["config"]["path"] = str(config.path)
            m["runs"].extend(new_runs)
            m["launcher"] = launcher
            m.setdefault("history", []).append(entry)

        manifest = update_manifest(sweep_dir, change)
    print(f"{'extended' if existing else 'created'} sweep {sweep_dir}: {len(new_runs)} new run(s) "
          f"({_grid_text({'runs': new_runs})}), {len(manifest['runs'])} in all; manifest {manifest_path(sweep_dir)}")
    return manifest


def cmd_status(args: argparse.Namespace) -> int:
    """``simulus sweep status DIR``: a table of the runs."""
    sweep_dir = Path(args.dir).expanduser().absolute()
    manifest = load_manifest(sweep_dir)
    statuses = observe_runs(sweep_dir, manifest)
    _record(sweep_dir, statuses)
    if args.json:
        print(json.dumps([s.to_json() for s in statuses], indent=2))
        return 0
    print(_header(sweep_dir, manifest))
    print(status_table(manifest, statuses))
    return 0


def cmd_resume(args: argparse.Namespace) -> int:
    """``simulus sweep resume DIR``: resubmit the runs that are not done (each from its last.ckpt)."""
    sweep_dir = Path(args.dir).expanduser().absolute()
    manifest = load_manifest(sweep_dir)
    launcher = _launcher_settings(manifest.get("launcher"), args)
    with contextlib.ExitStack() as stack:
        if launcher["kind"] == "local":
            stack.enter_context(local_launcher_lock(sweep_dir))  # before deciding what is not running
        return _resume(sweep_dir, manifest, launcher, args)


def _resume(sweep_dir: Path, manifest: dict, launcher: dict, args: argparse.Namespace) -> int:
    path = Path(manifest["config"]["path"])
    if not path.is_file():
        raise SweepError(f"the sweep's config {path} no longer exists: restore it to resume {sweep_dir}")
    sha, _ = _config_hash(path)
    if sha != manifest["config"].get("sha256"):
        raise SweepError(f"the sweep's config {path} changed since the sweep started: resumed runs would train "
                         "another config than the finished ones; restore it (or start a new sweep with --out)")
    statuses = observe_runs(sweep_dir, manifest)
    _record(sweep_dir, statuses)
    live = [s for s in statuses if s.live]
    todo = [s for s in statuses if s.state != "done" and not s.live]
    done = sum(s.state == "done" for s in statuses)
    if live:
        print(f"left alone: {len(live)} run(s) queued or running ({', '.join(s.run_id for s in live[:6])}"
              + (" ..." if len(live) > 6 else "") + ")")
    if not todo:
        print(f"nothing to resume in {sweep_dir}: {done} of {len(statuses)} runs done"
              + (f", {len(live)} queued or running" if live else ""))
        return 0
    by_id = _runs_by_id(manifest)
    runs = [by_id[s.run_id] for s in todo]
    executor = slurm_executor(sweep_dir, launcher["slurm"]) if launcher["kind"] == "slurm" else None
    resumed = [r["id"] for r in runs if has_checkpoint(sweep_dir / r["run_dir"])]

    def change(m: dict) -> None:
        m["launcher"] = launcher
        m.setdefault("history", []).append({"command": "resume", "at": _now(), "runs": [r["id"] for r in runs],
                                            "launcher": launcher["kind"], "argv": list(getattr(args, "_argv", []))})

    manifest = update_manifest(sweep_dir, change)
    print(f"resuming {len(runs)} run(s) of {sweep_dir} ({len(resumed)} from their last checkpoint, "
          f"{len(runs) - len(resumed)} from the start): {', '.join(r['id'] for r in runs)}")
    return _launch(sweep_dir, manifest, runs, launcher, executor=executor, locked=True)


def sweep_coverage(manifest: dict, statuses: Sequence[RunStatus]) -> dict[str, Any]:
    """How many runs of each task are in (done), and whether the sweep is complete: every run
    of the manifest done and, for a benchmark, every task of the benchmark in the sweep."""
    from .evaluation.scores import benchmark_tasks

    per_task: dict[str, dict[str, Any]] = {}
    for s in statuses:
        entry = per_task.setdefault(s.task, {"done": 0, "runs": 0, "seeds_done": [], "not_done": []})
        entry["runs"] += 1
        if s.state == "done":
            entry["done"] += 1
            entry["seeds_done"].append(s.seed)
        else:
            entry["not_done"].append(f"{s.run_id} ({s.state})")
    benchmark = manifest["benchmark"]
    expected = list(benchmark_tasks(benchmark))  # none without a task list (gym)
    missing_tasks = [t for t in expected if t not in per_task]
    done = sum(e["done"] for e in per_task.values())
    runs_complete = done == len(statuses)
    return {
        "runs": len(statuses), "done": done, "per_task": per_task, "runs_complete": runs_complete,
        "benchmark_tasks_missing": missing_tasks, "complete": runs_complete and not missing_tasks,
    }


def _coverage_lines(sweep_dir: Path, manifest: dict, coverage: dict) -> list[str]:
    from .benchmarks import benchmark

    rows = [["task", "runs in", "seeds done"]]
    for task, e in coverage["per_task"].items():
        rows.append([task, f"{e['done']}/{e['runs']}", ", ".join(map(str, sorted(e["seeds_done"]))) or "-"])
    lines = ["runs per task in the report:", *("  " + line for line in _table(rows, right={1}).splitlines())]
    not_done = [x for e in coverage["per_task"].values() for x in e["not_done"]]
    if coverage["runs_complete"]:
        lines.append(f"all {coverage['runs']} runs of the sweep are done")
    else:
        lines.append(f"INCOMPLETE: {coverage['done']} of {coverage['runs']} runs done; not done: "
                     f"{', '.join(not_done[:8])}{' ...' if len(not_done) > 8 else ''}. The report covers the "
                     f"finished runs only and is not the sweep's result: simulus sweep resume {sweep_dir}")
    missing = coverage["benchmark_tasks_missing"]
    if missing:
        title = benchmark(manifest["benchmark"]).title
        lines.append(f"PARTIAL BENCHMARK: the sweep has {len(coverage['per_task'])} of the "
                     f"{len(coverage['per_task']) + len(missing)} {title} tasks (missing: {', '.join(missing[:8])}"
                     f"{' ...' if len(missing) > 8 else ''}): not a complete {title} result")
    lines.append("sweep complete" if coverage["complete"] else "sweep NOT complete")
    return lines


def cmd_report(args: argparse.Namespace) -> int:
    """``simulus sweep report DIR``: ``simulus report`` over the sweep's runs, with the baselines."""
    from .benchmarks import benchmark as benchmark_record
    from .evaluation.report import ReportError, build_report, write_report

    sweep_dir = Path(args.dir).expanduser().absolute()
    manifest = load_manifest(sweep_dir)
    if args.reps < 1:
        raise SweepError("--reps must be positive")
    statuses = observe_runs(sweep_dir, manifest)
    _record(sweep_dir, statuses)
    coverage = sweep_coverage(manifest, statuses)
    done_dirs = [sweep_dir / _runs_by_id(manifest)[s.run_id]["run_dir"] for s in statuses if s.state == "done"]
    if not done_dirs:
        raise SweepError(f"no run of the sweep {sweep_dir} has finished yet ({len(statuses)} runs: simulus sweep "
                         f"status {sweep_dir}); nothing to report")
    benchmark = manifest["benchmark"]
    spec = benchmark_record(benchmark)
    baselines = [] if spec.baselines is None or [b.lower() for b in args.baselines] == ["none"] else list(args.baselines)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="simulus sweep report: warning: %(message)s", stream=sys.stderr)
    try:
        report = build_report(done_dirs, benchmark, baselines, reps=args.reps, seed=args.seed)
    except ReportError as err:
        raise SweepError(str(err)) from None
    out = Path(args.out).expanduser() if args.out else sweep_dir / "report"
    written = write_report(report, out, figures=not args.no_figures)
    lines = _coverage_lines(sweep_dir, manifest, coverage)
    _add_coverage_to_report(written, sweep_dir, coverage, lines)
    print(_header(sweep_dir, manifest))
    print(f"{spec.title}: {len(report.methods)} method(s)")
    for name, m in report.methods.items():
        est = m.estimates
        gap = est.get("optimality_gap")
        shown_gap = "" if gap is None or gap.value != gap.value else f"  optimality gap {gap.value:.3f}"  # none for raw returns
        print(f"  {name}: IQM {est['iqm'].value:.3f} [{est['iqm'].low:.3f}, {est['iqm'].high:.3f}]  "
              f"median {est['median'].value:.3f}  mean {est['mean'].value:.3f}{shown_gap}  "
              f"({len(m.tasks)} tasks x {m.runs_per_task} runs)")
    for line in lines:
        print(line)
    if report.warnings:
        print(f"{len(report.warnings)} warning(s); see {written['markdown']}")
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 1 if args.require_complete and not coverage["complete"] else 0


def _add_coverage_to_report(written: dict[str, Path], sweep_dir: Path, coverage: dict, lines: list[str]) -> None:
    """Put the sweep's coverage into report.json (``sweep``) and report.md (a section after the title)."""
    data = _read_json(written["json"])
    data["sweep"] = {"dir": str(sweep_dir), **coverage}
    write_json_atomic(written["json"], data)
    md = written["markdown"].read_text(encoding="utf-8").splitlines()
    verdict = "**Complete.**" if coverage["complete"] else "**Not complete: do not cite these numbers as the sweep's result.**"
    section = ["", "## Sweep", "", f"Sweep `{sweep_dir}`. {verdict}", "", "```", *lines, "```"]
    write_text_atomic(written["markdown"], "\n".join(md[:1] + section + md[1:]) + "\n")


# --------------------------------------------------------------------------- command line


def _add_launcher_options(parser: argparse.ArgumentParser, resume: bool) -> None:
    default = " (default: the sweep's)" if resume else ""
    parser.add_argument("--launcher", choices=LAUNCHERS, default=None,
                        help="slurm: one submitit job array; local: this machine, through submitit's local executor"
                        + (default or " (default: slurm when sbatch is on PATH, else local)"))
    parser.add_argument("--parallelism", type=int, default=None, metavar="N", help=f"local: runs at a time{default or ' (default: 1)'}")
    parser.add_argument("--local.gpus", dest="local_gpus", nargs="+", default=None, metavar="ID",
                        help="local: GPU ids to spread the runs over, one per run ('none': no GPU; default: the GPUs "
                        "CUDA_VISIBLE_DEVICES or torch show)")
    group = parser.add_argument_group("SLURM (submitit.SlurmExecutor) options" + default)
    group.add_argument("--slurm.partition", dest="slurm_partition", default=None)
    group.add_argument("--slurm.gpus_per_node", dest="slurm_gpus_per_node", type=int, default=None,
                       help="GPUs per run (default: 1)")
    group.add_argument("--slurm.cpus_per_task", dest="slurm_cpus_per_task", type=int, default=None)
    group.add_argument("--slurm.mem_gb", dest="slurm_mem_gb", type=float, default=None)
    group.add_argument("--slurm.timeout_min", dest="slurm_timeout_min", type=int, default=None,
                       help="time limit of one job (default: 1440); a run that needs longer checkpoints before it "
                       "and is requeued (up to --slurm.max_num_timeout times)")
    group.add_argument("--slurm.array_parallelism", dest="slurm_array_parallelism", type=int, default=None,
                       help="runs of the array at a time (default: all)")
    group.add_argument("--slurm.account", dest="slurm_account", default=None)
    group.add_argument("--slurm.qos", dest="slurm_qos", default=None)
    group.add_argument("--slurm.constraint", dest="slurm_constraint", default=None)
    group.add_argument("--slurm.signal_delay_s", dest="slurm_signal_delay_s", type=int, default=None,
                       help="submitit's preemption signal comes this long before the time limit (default: 90)")
    group.add_argument("--slurm.max_num_timeout", dest="slurm_max_num_timeout", type=int, default=None,
                       help="requeues after reaching the time limit (default: 20; preemptions do not count)")
    group.add_argument("--slurm.job_name", dest="slurm_job_name", default=None)
    group.add_argument("--slurm.setup", dest="slurm_setup", action="append", default=None, metavar="CMD",
                       help="a shell line run before the job (e.g. 'source .venv/bin/activate'); repeatable")
    group.add_argument("--slurm.additional", dest="slurm_additional", action="append", default=None,
                       metavar="KEY=VALUE", help="any other sbatch option (e.g. mail-type=END); repeatable")
    for action in group._group_actions:
        if action.metavar is None:
            action.metavar = {int: "N", float: "GB"}.get(action.type, "NAME")


def _parsers() -> dict[str, argparse.ArgumentParser]:
    create = argparse.ArgumentParser(
        prog="simulus sweep",
        description="Run a benchmark campaign: every task x seed of a config as one submitit job array (SLURM) or "
        "on this machine. Subcommands: simulus sweep status|resume|report DIR. Arguments after -- are "
        "simulus fit overrides shared by every run.",
        epilog="example: simulus sweep --config atari --tasks all --seeds 0 1 2 3 4 --out runs/sweeps/atari-100k "
        "--launcher slurm --slurm.partition gpu -- --trainer.precision bf16-mixed",
    )
    create.add_argument("--config", required=True, help="a benchmark config name (atari, dmc, craftax) or a YAML file")
    create.add_argument("--tasks", nargs="*", required=True, metavar="TASK",
                        help="'all' (the benchmark's tasks: 26 Atari 100K games, 18 DMC tasks, Craftax) or task "
                        "names; for a config of no benchmark, environment ids (CartPole-v1 ...)")
    create.add_argument("--seeds", nargs="*", type=int, required=True, metavar="SEED")
    create.add_argument("--out", required=True, help="the sweep directory (created, or appended to)")
    create.add_argument("--dry-run", action="store_true", help="show the runs and their commands; change nothing")
    create.add_argument("--no-check", action="store_true",
                        help="skip the simulus fit --print_config check of the arguments before submitting")
    _add_launcher_options(create, resume=False)
    status = argparse.ArgumentParser(prog="simulus sweep status", description="The runs of a sweep: state "
                                     "(pending / running / done / failed), env steps reached, final score.")
    status.add_argument("dir", metavar="DIR")
    status.add_argument("--json", action="store_true", help="print the statuses as JSON")
    resume = argparse.ArgumentParser(prog="simulus sweep resume", description="Resubmit every run of the sweep "
                                     "that is not done and not queued or running, each from its last.ckpt.")
    resume.add_argument("dir", metavar="DIR")
    _add_launcher_options(resume, resume=True)
    report = argparse.ArgumentParser(prog="simulus sweep report", description="simulus report over the sweep's "
                                     "finished runs, with the published baselines, and how many runs per task are in.")
    report.add_argument("dir", metavar="DIR")
    report.add_argument("--baselines", nargs="+", default=["all"], metavar="NAME",
                        help="published methods to compare with (default: all; 'none': none)")
    report.add_argument("--out", default=None, help="output directory (default: DIR/report)")
    report.add_argument("--reps", type=int, default=50_000, help="bootstrap replications (default: 50000)")
    report.add_argument("--seed", type=int, default=0, help="bootstrap seed (default: 0)")
    report.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    report.add_argument("--require-complete", action="store_true",
                        help="exit with status 1 when the sweep is not complete")
    return {"create": create, "status": status, "resume": resume, "report": report}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``simulus sweep``; returns the exit status (2: bad input, 1: runs not done)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, overrides = argv[:cut], argv[cut + 1:]
    parsers = _parsers()
    command = argv[0] if argv and argv[0] in ("status", "resume", "report") else "create"
    parser = parsers[command]
    args = parser.parse_args(argv[1:] if command != "create" else argv)
    args._argv = argv + (["--", *overrides] if overrides else [])
    try:
        if command != "create" and overrides:
            raise SweepError(f"simulus sweep {command} takes no fit overrides (after --): a sweep's overrides are "
                             "fixed when it is created")
        if command == "create":
            return cmd_create(args, overrides)
        return {"status": cmd_status, "resume": cmd_resume, "report": cmd_report}[command](args)
    except SweepError as err:
        print(f"simulus sweep{'' if command == 'create' else ' ' + command}: error: {err}", file=sys.stderr)
        return 2


def _entry(argv: list[str]) -> None:
    if argv and argv[0] == CHILD_COMMAND:
        _fit_child(argv[1:])
        return
    raise SystemExit(main(argv))


if __name__ == "__main__":  # python -m simulus.sweep: the real module, so that jobs pickle by reference
    from simulus import sweep as _sweep

    _sweep._entry(sys.argv[1:])
