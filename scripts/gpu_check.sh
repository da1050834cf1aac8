#!/usr/bin/env bash
# One command on the GPU machine answers the open performance questions (issue 46).
#
#   bash scripts/device_wheels.sh      # once, where PyPI is reachable: the wheels the GPU image lacks -> .whl/
#   bash scripts/gpu_check.sh          # on the GPU machine: at most 8 minutes, no network
#   bash scripts/gpu_check.sh DIR      # writes into DIR when $OUT is unset (default runs/gpu_check)
#   bash scripts/gpu_check.sh --dry-run [DIR]   # tiny shapes on the CPU, the local venv (tests/test_gpu_check.py)
#   bash scripts/gpu_check.sh --no-wheels       # the interpreter's own packages, .whl/ not installed
#
# Writes gpu_check.json (rewritten after every stage, so a run cut off still holds what it
# finished) and gpu_check.log (every command and its output) under $OUT, or DIR. The stages, most
# important first, each with its own timeout:
#   1 machine facts: GPU, driver, torch, CUDA, the LPIPS weights
#   2 world-model, controller and tokenizer steps at the paper's Atari shapes, fp32 (TF32) and
#     bf16: s/step, MFU against matmul peaks timed on that GPU, peak GPU memory, host syncs
#   3 benchmarks/run_cost.py --config atari on the GPU (bf16): projected hours of one Atari-100K
#     run per phase, beside the paper's 12 h on an RTX 4090
#   4 two epochs of a real `simulus fit --config atari` (Breakout) on --trainer.accelerator gpu
#     --trainer.precision bf16-mixed, every phase from epoch 1 (fewer steps than the paper's):
#     seconds per epoch and per phase from the run's TensorBoard scalars time/*
#   5 the device-marked tests (tests/conftest.py DEVICE_TESTS) with SIMULUS_TEST_DEVICE=cuda
# The JSON sets each figure beside its goal (`goals`); where a goal is missed it keeps the
# step's torch.profiler top-10 ops by CUDA time. Without CUDA every GPU stage is marked
# skipped: nothing measured on the CPU is reported for the GPU (except in --dry-run, whose JSON
# says dry_run: true and judges no goal).
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
DRY=0
NO_WHEELS=0
DIR=""
for arg in "$@"; do
  case "$arg" in
    --dry-run) DRY=1 ;;
    --no-wheels) NO_WHEELS=1 ;;
    -h|--help) sed -n '2,27p' "$0"; exit 0 ;;
    *) DIR="$arg" ;;
  esac
done
T0="$(date +%s)"
OUTDIR="${OUT:-${DIR:-$ROOT/runs/gpu_check}}"
mkdir -p "$OUTDIR"
LOG="$OUTDIR/gpu_check.log"
: > "$LOG"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/simulus_gpu_check.XXXXXX")"  # wheels, the fit's run: never sent back under $OUT

if [[ -n "${PYTHON:-}" ]]; then
  PY="$PYTHON"
elif [[ $DRY == 1 && -x "$ROOT/.venv/bin/python" ]]; then
  PY="$ROOT/.venv/bin/python"
else
  PY="$(command -v python3.12 || command -v python3 || command -v python)"
fi

SITE=""
if [[ $DRY == 0 && $NO_WHEELS == 0 ]]; then
  # the wheels the image lacks (scripts/device_wheels.txt), offline; pip where the image has
  # it, else unpacked as they are (a wheel is a zip of its installed files)
  if compgen -G "$ROOT/.whl/*.whl" > /dev/null; then
    SITE="$WORK/site"
    mkdir -p "$SITE"
    echo "== installing $(ls "$ROOT"/.whl/*.whl | wc -l) wheels from .whl/ into $SITE" >> "$LOG"
    if ! "$PY" -m pip install --no-index --no-deps --find-links "$ROOT/.whl" --target "$SITE" \
        "$ROOT"/.whl/*.whl >> "$LOG" 2>&1; then
      echo "pip install failed (or no pip): unpacking the wheels instead" >> "$LOG"
      "$PY" -c 'import sys, zipfile; [zipfile.ZipFile(w).extractall(sys.argv[1]) for w in sys.argv[2:]]' \
        "$SITE" "$ROOT"/.whl/*.whl >> "$LOG" 2>&1
    fi
  else
    echo "== no .whl/ here (run bash scripts/device_wheels.sh where PyPI is reachable): using what the image has" >> "$LOG"
  fi
fi
# simulus from the tree; the benchmarks' shared _measure; the wheels
export PYTHONPATH="$ROOT/src:$ROOT/benchmarks${SITE:+:$SITE}${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONWARNINGS="${PYTHONWARNINGS:-ignore}"
export SDL_VIDEODRIVER="${SDL_VIDEODRIVER:-dummy}"

DRIVER="$WORK/gpu_check.py"
cat > "$DRIVER" <<'PYEOF'
"""gpu_check's driver: runs the stages, each command under its own timeout, and rewrites the JSON after each."""
import contextlib
import glob
import json
import os
import runpy
import subprocess
import sys
import time
from pathlib import Path

ROOT, OUTDIR, WORK, LOG = Path(os.environ["GC_ROOT"]), Path(os.environ["GC_OUT"]), Path(os.environ["GC_WORK"]), Path(os.environ["GC_LOG"])
DRY = os.environ["GC_DRY"] == "1"
STARTED = float(os.environ.get("GC_T0") or time.time())  # when gpu_check.sh started (the wheels' install counts)
BENCH = ROOT / "benchmarks"
JSON_PATH = OUTDIR / "gpu_check.json"
LOGS = OUTDIR / "logs"
PAPER_ATARI_HOURS_RTX4090 = 12.0
BUDGET_S = 480  # the whole check: 8 minutes
GOALS = {  # key: (text, comparison, target)
    "wm_bf16_mfu": ("Atari world-model step, bf16: MFU >= 40% of the measured bf16 matmul peak", ">=", 0.40),
    "controller_bf16_mfu": ("Atari controller step, bf16: MFU >= 30% of the measured bf16 matmul peak", ">=", 0.30),
    "host_syncs_per_step": ("host syncs per step (every step benchmark, every precision counted): 0", "<=", 0),
    "atari100k_hours": ("projected Atari-100K run on one GPU (run_cost.py, bf16): <= 2 h", "<=", 2.0),
    "wm_peak_gpu_memory_gb": ("peak GPU memory of the world-model step at batch 32: <= 16 GB", "<=", 16.0),
}


def log(text: str) -> None:
    with LOG.open("a") as f:
        f.write(text.rstrip("\n") + "\n")


def write(report: dict) -> None:
    tmp = JSON_PATH.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, JSON_PATH)


def last_json(text: str):
    for line in reversed(text.strip().splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                return None
    return None


def facts() -> dict:
    """Stage 1: the machine (printed as one JSON line)."""
    import platform

    out = {"python": platform.python_version(), "cpus": os.cpu_count(), "host": platform.node()}
    try:
        import torch

        out.update(torch=torch.__version__, cuda=torch.version.cuda, cuda_available=torch.cuda.is_available(),
                   cudnn=torch.backends.cudnn.version() if torch.backends.cudnn.is_available() else None)
        if torch.cuda.is_available():
            p = torch.cuda.get_device_properties(0)
            out.update(gpu=p.name, gpu_memory_gb=round(p.total_memory / 2**30, 1), gpus=torch.cuda.device_count(),
                       capability=f"{p.major}.{p.minor}", bf16_supported=torch.cuda.is_bf16_supported())
    except Exception as e:  # noqa: BLE001 - a broken torch is a fact too
        out["torch_error"] = repr(e)
    try:
        smi = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total,power.limit,clocks.max.sm",
                              "--format=csv,noheader"], capture_output=True, text=True, timeout=20)
        out["nvidia_smi"] = smi.stdout.strip() or smi.stderr.strip()
        out["driver"] = smi.stdout.split(",")[1].strip() if smi.returncode == 0 and "," in smi.stdout else None
    except (OSError, subprocess.SubprocessError) as e:
        out["nvidia_smi"], out["driver"] = f"not run: {e}", None
    for name in ("lightning", "torchmetrics", "gymnasium", "ale_py", "jsonargparse", "tensorboard", "cv2", "pytest"):
        try:
            module = __import__(name)
            out.setdefault("packages", {})[name] = getattr(module, "__version__", "present")
        except Exception as e:  # noqa: BLE001
            out.setdefault("packages", {})[name] = f"missing ({type(e).__name__})"
    try:
        from simulus.nn.perceptual import LPIPS

        LPIPS.from_pretrained()
        out["lpips_weights"] = True
    except Exception:  # noqa: BLE001
        out["lpips_weights"] = False
    print(json.dumps(out))
    return out


def run_in_process(job: dict) -> int:
    """One job in this process (the dry run's runner: one interpreter, one import of torch)."""
    argv, code = job["argv"], 0
    old = sys.argv
    with open(LOGS / f"{job['name']}.out", "w") as out, contextlib.redirect_stdout(out):
        try:
            if argv[0] == "--facts":
                facts()
            elif argv[0] == "-m":
                sys.argv = [argv[1], *argv[2:]]
                runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
            else:
                sys.argv = list(argv)
                runpy.run_path(argv[0], run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException as e:  # noqa: BLE001
            import traceback

            traceback.print_exc(file=sys.stderr)
            print(f"job failed: {e!r}", file=sys.stderr)
            code = 1
        finally:
            sys.argv = old
    return code


def run_jobs(jobs: list[dict], timeout: float, env: dict | None = None) -> dict:
    """``{name: (rc, seconds, json)}``. On the GPU each job is its own process under its own
    timeout (rc 124 when cut); in the dry run the jobs share one runner process."""
    results = {}
    if DRY and all(j.get("group", True) for j in jobs):
        spec = WORK / f"jobs_{jobs[0]['name']}.json"
        spec.write_text(json.dumps(jobs))
        t0 = time.time()
        cmd = [sys.executable, __file__, "--run-jobs", str(spec)]
        log(f"$ {' '.join(cmd)}  # {', '.join(j['name'] for j in jobs)}")
        with LOG.open("a") as f:
            try:
                subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, timeout=timeout, env=env)
            except subprocess.TimeoutExpired:
                log(f"!! the runner passed its {timeout:.0f} s")
        for j in jobs:
            rc_file = LOGS / f"{j['name']}.rc"
            rc = int(rc_file.read_text()) if rc_file.exists() else 124
            out = (LOGS / f"{j['name']}.out").read_text() if (LOGS / f"{j['name']}.out").exists() else ""
            results[j["name"]] = (rc, None, last_json(out))
        log(f"   ({time.time() - t0:.1f} s)")
        return results
    for j in jobs:
        argv = j["argv"]
        cmd = [sys.executable, __file__, "--facts"] if argv[0] == "--facts" else [sys.executable, *argv]
        log(f"$ {' '.join(cmd)}  # timeout {j['timeout']} s")
        t0 = time.time()
        with open(LOGS / f"{j['name']}.out", "w") as out, LOG.open("a") as err:
            try:
                rc = subprocess.run(cmd, stdout=out, stderr=err, timeout=j["timeout"], env=env).returncode
            except subprocess.TimeoutExpired:
                rc = 124
                log(f"!! {j['name']} passed its {j['timeout']} s timeout")
        seconds = round(time.time() - t0, 1)
        text = (LOGS / f"{j['name']}.out").read_text()
        log(text[-4000:])
        log(f"   rc {rc}, {seconds} s")
        results[j["name"]] = (rc, seconds, last_json(text))
    return results


def judge(key: str, figure) -> dict:
    text, op, target = GOALS[key]
    met = None
    if figure is not None and not DRY:
        met = figure >= target if op == ">=" else figure <= target
    return {"goal": text, "target": target, "figure": figure, "met": met}


def main() -> None:
    LOGS.mkdir(parents=True, exist_ok=True)
    started = time.time()
    left_out = [line.split("left-out:", 1)[1].strip() for line in (ROOT / "scripts" / "device_wheels.txt").read_text().splitlines()
                if "left-out:" in line]
    report = {"dry_run": DRY, "started": time.strftime("%Y-%m-%d %H:%M:%S"), "stages": {}, "goals": {},
              "left_out": {"wheels": left_out,
                           "not_checked": ["DMC (dm-control / mujoco) and Craftax (craftax / jax) runs: their wheels "
                                           "do not fit the 64 MiB the device machine takes",
                                           "simulus report and the RliableCallback (rliable, scipy, pandas, matplotlib)"]},
              "paper": {"atari100k_hours_rtx4090": PAPER_ATARI_HOURS_RTX4090}}
    if DRY:
        report["note"] = "dry run: tiny shapes on the CPU; no figure here is a GPU figure and no goal is judged"
    write(report)

    # ---------------------------------------------------------------- 1 facts
    fact = run_jobs([{"name": "facts", "argv": ["--facts"], "timeout": 20, "group": False}], 20)["facts"][2] or {}
    report["stages"]["1_facts"] = fact
    cuda = bool(fact.get("cuda_available"))
    write(report)
    device = "cuda" if cuda else "cpu"
    if not cuda and not DRY:
        why = "no CUDA device (torch.cuda.is_available() is False): nothing is measured on the CPU for the GPU"
        for stage in ("2_steps", "3_run_cost", "4_fit", "5_tests"):
            report["stages"][stage] = {"skipped": True, "reason": why}
        for key in GOALS:
            report["goals"][key] = judge(key, None)
        report["total_s"] = round(time.time() - started, 1)
        write(report)
        print(json.dumps(report["stages"]["1_facts"]))
        print(f"no CUDA here: stages 2-5 skipped; see {JSON_PATH}")
        return

    # ---------------------------------------------------------------- 2 steps
    if DRY:
        quick = ["--device", "cpu", "--precision", "fp32", "--steps", "1", "--peak-budget", "0.05"]
        steps = [
            {"name": "wm_step", "argv": [str(BENCH / "wm_step.py"), "--config", "tiny", *quick], "timeout": 60},
            {"name": "controller_step", "argv": [str(BENCH / "controller_step.py"), "--config", "tiny", *quick],
             "timeout": 60},
            {"name": "tokenizer_step", "argv": [str(BENCH / "tokenizer_step.py"), "--config", "tiny", "--data.env.id",
                                                "Breakout", *quick], "timeout": 60},
        ]
        cost = {"name": "run_cost", "argv": [str(BENCH / "run_cost.py"), "--config", "tiny", "--collect", "100",
                                             "--device", "cpu"], "timeout": 60}
    else:
        gpu = ["--device", "cuda", "--precision", "both", "--steps", "3", "--profile"]
        steps = [  # the paper's Atari shapes (the presets: synthetic tokens and frames of those shapes)
            {"name": "wm_step", "argv": [str(BENCH / "wm_step.py"), "--benchmark", "atari", *gpu], "timeout": 60},
            {"name": "controller_step", "argv": [str(BENCH / "controller_step.py"), "--preset", "atari",
                                                 "--cached-tokens", *gpu], "timeout": 60},
            {"name": "tokenizer_step", "argv": [str(BENCH / "tokenizer_step.py"), "--batch", "128", *gpu],
             "timeout": 45},
        ]
        cost = {"name": "run_cost", "argv": [str(BENCH / "run_cost.py"), "--config", "atari", "--device", "cuda",
                                             "--precision", "bf16", "--collect", "400", "--steps", "2"], "timeout": 75}
    fit_root = WORK / "fit"
    if DRY:
        fit_args = ["--config", "tiny", "--trainer.max_epochs", "2"]
    else:
        fit_args = ["--config", "atari", "--data.env.id", "Breakout", "--trainer.accelerator", "gpu",
                    "--trainer.devices", "1", "--trainer.precision", "bf16-mixed", "--trainer.max_epochs", "2",
                    "--data.replay_storage", "memory",
                    # every phase from epoch 1, at the paper's batches, fewer steps than its 200 / 200 / 80
                    "--model.schedule.tokenizer", "{steps: 40, batch_size: 128, start_after: 0}",
                    "--model.schedule.world_model", "{steps: 40, batch_size: 32, start_after: 0}",
                    "--model.schedule.controller", "{steps: 16, batch_size: 128, start_after: 0}"]
        if not fact.get("lpips_weights"):
            fit_args += ["--model.tokenizer.image.perceptual_weight", "0"]
    fit_args += ["--trainer.callbacks", "[]", "--trainer.default_root_dir", str(fit_root),
                 "--trainer.enable_progress_bar", "false"]
    fit = {"name": "fit", "argv": ["-m", "simulus.cli", "fit", *fit_args], "timeout": 130}

    if DRY:  # one runner process for stages 2-4 (one import of torch and simulus), then read stage by stage
        results = run_jobs([*steps, cost, fit], 240)
    else:
        results = run_jobs(steps, sum(j["timeout"] for j in steps))
    stage2 = {}
    for j in steps:
        rc, seconds, data = results[j["name"]]
        stage2[j["name"]] = {"rc": rc, "seconds": seconds, "command": " ".join(j["argv"]).replace(str(ROOT) + "/", ""),
                             **(data or {"error": "no JSON (see gpu_check.log)"})}
    wm, ctrl, tok = (stage2[n] for n in ("wm_step", "controller_step", "tokenizer_step"))
    syncs = {n: s.get("sync_ops_per_step") for n, s in stage2.items() if not s.get("skipped")}
    known = [v for v in syncs.values() if v is not None]
    report["goals"]["wm_bf16_mfu"] = judge("wm_bf16_mfu", wm.get("mfu_bf16"))
    report["goals"]["controller_bf16_mfu"] = judge("controller_bf16_mfu", ctrl.get("mfu_bf16"))
    report["goals"]["host_syncs_per_step"] = {**judge("host_syncs_per_step", max(known) if known else None),
                                              "per_benchmark": syncs,
                                              "names": {n: s.get("sync_ops") for n, s in stage2.items()}}
    report["goals"]["wm_peak_gpu_memory_gb"] = judge("wm_peak_gpu_memory_gb", wm.get("peak_gpu_memory_gb"))
    # the profile is kept where its step missed a goal
    missed = {"wm_step": report["goals"]["wm_bf16_mfu"]["met"] is False
              or report["goals"]["wm_peak_gpu_memory_gb"]["met"] is False
              or (syncs.get("wm_step") or 0) > 0,
              "controller_step": report["goals"]["controller_bf16_mfu"]["met"] is False
              or (syncs.get("controller_step") or 0) > 0,
              "tokenizer_step": (syncs.get("tokenizer_step") or 0) > 0}
    for name, s in stage2.items():
        if not missed.get(name) and not DRY:
            s.pop("profile_top10", None)
    report["stages"]["2_steps"] = stage2
    write(report)

    # ---------------------------------------------------------------- 3 run cost
    if not DRY:
        results.update(run_jobs([cost], cost["timeout"]))
    rc, seconds, data = results["run_cost"]
    report["stages"]["3_run_cost"] = {"rc": rc, "seconds": seconds, **(data or {"error": "no JSON (see gpu_check.log)"}),
                                      "paper_hours_rtx4090": PAPER_ATARI_HOURS_RTX4090}
    report["goals"]["atari100k_hours"] = {**judge("atari100k_hours", (data or {}).get("total_hours")),
                                          "per_phase_hours": (data or {}).get("hours"),
                                          "paper_hours_rtx4090": PAPER_ATARI_HOURS_RTX4090}
    write(report)

    # ---------------------------------------------------------------- 4 fit
    if not DRY:
        results.update(run_jobs([fit], fit["timeout"]))
    rc, seconds, _ = results["fit"]
    report["stages"]["4_fit"] = {"rc": rc, "seconds": seconds, "command": "simulus fit " + " ".join(fit_args),
                                 **fit_times(fit_root)}
    write(report)

    # ---------------------------------------------------------------- 5 tests
    tests = ["tests/test_world_model.py", "tests/test_cli.py", "tests/test_exact_resume.py", "tests/test_gpu_check.py"]
    pytest_args = ["-m", "pytest", "-q", "-m", "device", "-p", "no:cacheprovider", *tests]
    if DRY:  # the selection only: the tests themselves run in the default suite
        pytest_args += ["--collect-only"]
    env = {**os.environ, "SIMULUS_TEST_DEVICE": device, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    if DRY:
        env.pop("PYTEST_XDIST_WORKER", None)
    remaining = BUDGET_S - (time.time() - STARTED)  # worst case before: 20 + 165 + 75 + 130 s and the wheels
    timeout = 30 if DRY else max(20, min(120, int(remaining) - 10))
    rc, seconds, _ = run_jobs([{"name": "tests", "argv": pytest_args, "timeout": timeout, "group": False}],
                              timeout, env=env)["tests"]
    text = (LOGS / "tests.out").read_text()
    summary = next((line for line in reversed(text.splitlines()) if line.strip()), "")
    report["stages"]["5_tests"] = {"rc": rc, "seconds": seconds, "device": device, "summary": summary,
                                   "failed": [line.split(" ", 1)[1] for line in text.splitlines()
                                              if line.startswith("FAILED ")],
                                   "command": f"SIMULUS_TEST_DEVICE={device} python " + " ".join(pytest_args)}
    report["total_s"] = round(time.time() - STARTED, 1)
    write(report)
    print(json.dumps({k: v for k, v in report["goals"].items()}, indent=1))
    print(f"wrote {JSON_PATH} and {LOG}")


def fit_times(root: Path) -> dict:
    """Seconds per epoch and per phase from the run's TensorBoard scalars ``time/*``."""
    files = sorted(glob.glob(str(root / "**" / "events.out.tfevents.*"), recursive=True))
    if not files:
        return {"error": f"no TensorBoard events under {root}"}
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError as e:
        return {"error": f"tensorboard not importable: {e}"}
    scalars: dict[str, list] = {}
    for f in files:
        acc = EventAccumulator(f, size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            if tag.startswith(("time/", "perf/")):
                scalars.setdefault(tag, []).extend(round(e.value, 3) for e in acc.Scalars(tag))
    out = {"per_epoch": scalars, "events": [os.path.relpath(f, root) for f in files]}
    epochs = scalars.get("time/epoch_s", [])
    if epochs:
        out["seconds_per_epoch"] = epochs
    return out


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--facts":
        facts()
    elif len(sys.argv) > 2 and sys.argv[1] == "--run-jobs":
        LOGS.mkdir(parents=True, exist_ok=True)
        for job in json.loads(Path(sys.argv[2]).read_text()):
            t0 = time.time()
            code = run_in_process(job)
            (LOGS / f"{job['name']}.rc").write_text(str(code))
            print(f"[{job['name']}] rc {code}, {time.time() - t0:.1f} s", flush=True)
    else:
        main()
PYEOF

echo "== gpu_check $(date -u +%FT%TZ) dry_run=$DRY python=$PY out=$OUTDIR" >> "$LOG"
GC_T0="$T0" GC_ROOT="$ROOT" GC_OUT="$OUTDIR" GC_WORK="$WORK" GC_LOG="$LOG" GC_DRY="$DRY" "$PY" "$DRIVER"
rc=$?
rm -rf "$WORK"
exit $rc
