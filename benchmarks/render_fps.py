"""Frames a second of a DMC task's 64x64 camera frames: dm_control's ``physics.render`` (the path
``DMCEnv.render`` took before) against ``simulus.envs.dmc.FrameRenderer`` (what ``DMCEnv(image=True)``
observes), and the renderer with smaller shadow maps.

    MUJOCO_GL=egl python benchmarks/render_fps.py
    MUJOCO_GL=egl python benchmarks/render_fps.py --frames 500 --shadow-sizes 1024 512 0 --busy 2

Each path renders the same sequence of states (one physics, seeded random actions between
frames; only the render is timed), in a process of its own: GL contexts of one process with
different shadow-map sizes change each other's frames (llvmpipe; seen with dm_control's context
after a renderer with another size had rendered), which an env never does (all of its frames
come from one renderer). The paths take turns, ``--repeats`` rounds of ``--frames`` frames each,
so that a machine whose load changes slows them alike; a path's number is the median of its
rounds. ``cpu_ms`` is the process's CPU time a frame, all threads (Mesa's llvmpipe rasterizes on
its own threads), which is what a frame costs a machine that is busy with anything else.
``--busy N`` runs N processes that keep a core each busy with matrix products while it measures.
Each path's frames are compared with dm_control's: ``equal`` is the fraction of frames that are
byte for byte the same, ``max_abs_diff`` the largest difference of a channel, ``pixels_differing``
the mean count of differing pixels a frame.

The last line is JSON: ``{task, size, camera_id, mujoco_gl, gl_renderer, frames, repeats, busy,
paths: {name: {fps, cpu_ms, equal, max_abs_diff, pixels_differing}}, speedup}`` with ``speedup``
the fps of each path over dm_control's.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def _busy(seconds: float) -> None:
    import numpy as np

    a = np.random.default_rng(0).random((256, 256))
    end = time.time() + seconds
    while time.time() < end:
        a = a @ a
        a /= np.abs(a).max()


def _gl_renderer(renderer) -> str | None:
    try:
        from OpenGL import GL

        renderer._renderer._gl_context.make_current()
        return GL.glGetString(GL.GL_RENDERER).decode()
    except Exception:  # pragma: no cover - an informative field only
        return None


def _states(task: str, frames: int, seed: int):
    """The env, its physics and ``frames`` physics states of a seeded random-action trajectory."""
    import numpy as np

    from simulus.envs.dmc import make_dmc_env

    env = make_dmc_env(task, seed=seed)
    physics = env.unwrapped.dm_env.physics
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    states = []
    for _ in range(frames):
        _, _, _, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        if truncated:
            env.reset()
        states.append(physics.get_state().copy())
    return env, physics, states


def worker(path: str, task: str, size: int, camera: int, frames: int, seed: int, out: Path) -> None:
    """One round of one path: its frames (``out``, .npy) and its timing (printed as JSON)."""
    import numpy as np

    from simulus.envs.dmc import FrameRenderer

    env, physics, states = _states(task, frames, seed)
    gl = None
    if path == "dm_control":
        def fn():
            return physics.render(size, size, camera_id=camera)
    else:
        shadow = None if path == "renderer" else int(path.removeprefix("renderer_shadow"))
        renderer = FrameRenderer(physics, size, size, camera, shadow_size=shadow)
        fn = renderer.render
        gl = _gl_renderer(renderer)

    def set_state(state):
        with physics.reset_context():
            physics.set_state(state)

    for state in states[:5]:  # the context made, caches warm
        set_state(state)
        fn()
    wall = cpu = 0.0
    result = np.empty((len(states), size, size, 3), np.uint8)
    for i, state in enumerate(states):
        set_state(state)
        w0, c0 = time.perf_counter(), time.process_time()
        result[i] = fn()
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
    np.save(out, result)
    print(json.dumps({"wall": wall / len(states), "cpu": cpu / len(states), "gl_renderer": gl}), flush=True)
    os._exit(0)  # dm_control's render contexts free themselves on exit through a thread pool already shut down


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="cartpole-balance")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--camera-id", type=int, default=None, help="default: DreamerV3's camera for the domain")
    p.add_argument("--frames", type=int, default=300, help="frames a round (default 300)")
    p.add_argument("--repeats", type=int, default=3, help="rounds a path (default 3)")
    p.add_argument("--shadow-sizes", type=int, nargs="*", default=[1024, 512, 0],
                   help="also time the renderer with these shadow-map sizes (0: no shadows)")
    p.add_argument("--busy", type=int, default=0, help="processes keeping a core each busy meanwhile")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()

    from simulus.envs.dmc import default_camera

    camera = default_camera(args.task) if args.camera_id is None else args.camera_id
    if args.worker:
        worker(args.worker, args.task, args.size, camera, args.frames, args.seed, Path(args.out))
    import numpy as np

    paths = ["dm_control", "renderer", *(f"renderer_shadow{s}" for s in args.shadow_sizes)]
    busy = [multiprocessing.Process(target=_busy, args=(3600.0,), daemon=True) for _ in range(args.busy)]
    for proc in busy:
        proc.start()
    walls: dict[str, list[float]] = {name: [] for name in paths}
    cpus: dict[str, list[float]] = {name: [] for name in paths}
    frames: dict[str, np.ndarray] = {}
    gl = None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for _ in range(args.repeats):
                for name in paths:
                    out = Path(tmp) / f"{name}.npy"
                    cmd = [sys.executable, __file__, "--worker", name, "--out", str(out), "--task", args.task,
                           "--size", str(args.size), "--camera-id", str(camera), "--frames", str(args.frames),
                           "--seed", str(args.seed)]
                    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ})
                    lines = proc.stdout.strip().splitlines()
                    if proc.returncode or not lines:
                        raise SystemExit(f"{name}: the worker failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
                    timing = json.loads(lines[-1])
                    walls[name].append(timing["wall"])
                    cpus[name].append(timing["cpu"])
                    gl = gl or timing["gl_renderer"]
                    frames[name] = np.load(out)
    finally:
        for proc in busy:
            proc.terminate()
            proc.join()

    reference = frames["dm_control"].astype(np.int16)
    results = {}
    for name in paths:
        d = np.abs(frames[name].astype(np.int16) - reference)
        per_frame_max = d.reshape(len(d), -1).max(1)
        wall, cpu = statistics.median(walls[name]), statistics.median(cpus[name])
        results[name] = {"fps": round(1.0 / wall, 1), "cpu_ms": round(1e3 * cpu, 3),
                         "equal": round(float((per_frame_max == 0).mean()), 4), "max_abs_diff": int(d.max()),
                         "pixels_differing": round(float((d.max(-1) > 0).sum((1, 2)).mean()), 2)}
    print(f"{'path':<22} {'fps':>8} {'cpu ms':>8} {'equal':>6} {'max diff':>9} {'px differing':>13}")
    for name, row in results.items():
        print(f"{name:<22} {row['fps']:>8.1f} {row['cpu_ms']:>8.2f} {row['equal']:>6.2f} "
              f"{row['max_abs_diff']:>9d} {row['pixels_differing']:>13.2f}")
    base = results["dm_control"]["fps"]
    print(json.dumps({"task": args.task, "size": args.size, "camera_id": camera,
                      "mujoco_gl": os.environ.get("MUJOCO_GL"), "gl_renderer": gl, "frames": args.frames,
                      "repeats": args.repeats, "busy": args.busy, "paths": results,
                      "speedup": {name: round(row["fps"] / base, 2) for name, row in results.items()}}), flush=True)


if __name__ == "__main__":
    main()
