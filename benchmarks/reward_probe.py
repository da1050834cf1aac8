"""Does a run's world model see the rewards and terminations stored in its own replay?

    python benchmarks/reward_probe.py --config configs/suite/minigrid_empty_6x6.yaml \\
        --checkpoint runs/suite/minigrid_empty_6x6/seed_0/checkpoints/last.ckpt

Loads the checkpoint with its replay (``simulus.visualize.load_run``), runs the world
model on segments of ``--segment`` blocks that end at each stored step with a non-zero
reward, at each terminal step, and at ``--others`` uniformly drawn other steps, and
reads its reward prediction and termination probability at the segment's last step.
A sparse-reward task whose controller starts before the world model predicts its rare
rewards learns from imagined episodes without them (docs/learning_suite.md, the MiniGrid diagnosis).

Prints readable lines, then as the LAST line one JSON object: ``steps``,
``rewarded_steps``, ``terminal_steps`` and, for ``rewarded`` / ``terminal`` / ``other``
steps, ``count``, ``reward_true_mean``, ``reward_pred_mean`` / ``_min`` / ``_max``,
``reward_mae``, ``p_terminal_mean`` / ``_min`` / ``_max`` (null where there are none).
"""

from __future__ import annotations

import json

import numpy as np
import torch

from _probe import load_probed_run, probe_parser


@torch.no_grad()
def predict_at(agent, buffer, ends: np.ndarray, segment: int, chunk: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(predicted reward, termination probability, stored reward) at each step of ``ends``,
    each seen as the last block of a segment of up to ``segment`` blocks of its episode."""
    wm = agent.world_model
    starts_all = buffer.data["episode_start"][: len(buffer)]
    preds, probs, trues = [], [], []
    for i in range(0, len(ends), chunk):
        end = ends[i:i + chunk]
        start = np.maximum(end - segment + 1, starts_all[end])
        obs_tokens, actions, rewards, _, _, codebook = wm.inputs(buffer.segments(start, segment, ends=end))
        reward, done_prob = wm.net.predict_blocks(obs_tokens, actions, codebook)
        rows, last = torch.arange(len(end)), torch.from_numpy(end - start)
        preds.append(reward[rows, last])
        probs.append(done_prob[rows, last])
        trues.append(rewards[rows, last].float())
    if not preds:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    return tuple(torch.cat(x).numpy() for x in (preds, probs, trues))


STATS = {  # name -> f(predicted reward, p(terminal), stored reward) over a group of steps
    "reward_true_mean": lambda pred, term, true: true.mean(),
    "reward_pred_mean": lambda pred, term, true: pred.mean(),
    "reward_pred_min": lambda pred, term, true: pred.min(),
    "reward_pred_max": lambda pred, term, true: pred.max(),
    "reward_mae": lambda pred, term, true: np.abs(pred - true).mean(),
    "p_terminal_mean": lambda pred, term, true: term.mean(),
    "p_terminal_min": lambda pred, term, true: term.min(),
    "p_terminal_max": lambda pred, term, true: term.max(),
}


def summary(pred: np.ndarray, p_term: np.ndarray, true: np.ndarray) -> dict:
    """``count`` and :data:`STATS` of one group of steps (``None`` each for an empty group)."""
    return {"count": int(pred.size),
            **{k: round(float(f(pred, p_term, true)), 4) if pred.size else None for k, f in STATS.items()}}


def main(argv: list[str] | None = None) -> dict:
    p = probe_parser(__doc__)
    p.add_argument("--segment", type=int, default=10, help="blocks of context, the probed step last (default 10)")
    p.add_argument("--others", type=int, default=200, help="other steps drawn uniformly (default 200)")
    args, overrides = p.parse_known_args(argv)  # the rest: the run's config overrides, e.g. --model.x 1
    agent, dm = load_probed_run("reward_probe", args, overrides)
    buffer = dm.buffer
    n = len(buffer)
    reward = buffer.data["reward"][:n]
    terminal = np.asarray(buffer.data["terminated"][:n], dtype=bool)
    rewarded = np.nonzero(reward != 0)[0]
    terminals = np.nonzero(terminal)[0]
    rest = np.nonzero((reward == 0) & ~terminal)[0]
    others = np.random.default_rng(args.seed).choice(rest, min(args.others, rest.size), replace=False) if rest.size else rest
    out = {"steps": n, "rewarded_steps": int(rewarded.size), "terminal_steps": int(terminals.size)}
    probed = np.union1d(np.union1d(rewarded, terminals), others)  # sorted; a step in two groups is run once
    predicted = predict_at(agent, buffer, probed, args.segment)
    for name, ends in (("rewarded", rewarded), ("terminal", terminals), ("other", others)):
        rows = np.searchsorted(probed, ends)
        out[name] = summary(*(x[rows] for x in predicted))
        s = out[name]
        line = f"{name:>9}: {s['count']:>6} steps"
        if s["count"]:
            line += (f", reward true {s['reward_true_mean']:.3f} predicted {s['reward_pred_mean']:.3f} "
                     f"({s['reward_pred_min']:.3f}..{s['reward_pred_max']:.3f}, MAE {s['reward_mae']:.3f}), "
                     f"p(terminal) {s['p_terminal_mean']:.3f} ({s['p_terminal_min']:.3f}..{s['p_terminal_max']:.3f})")
        print(line)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
