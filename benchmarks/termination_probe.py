"""Do a run's imagined episodes end as often as its real ones, and where does the
difference come from?

    python benchmarks/termination_probe.py --config configs/suite/cartpole_pixels.yaml \\
        --checkpoint runs/suite/cartpole_pixels/seed_0/checkpoints/last.ckpt

Loads the checkpoint with its replay (``simulus.visualize.load_run``). Any observation
modality. ``t`` counts rollout steps: step ``t`` feeds ``(o_t, a_t)`` and predicts
``d_t`` (the termination after ``a_t``) and ``o_(t+1)``, as imagination does (SPEC 7).

- **replay**: the stored termination rate per step (all steps, and the newer half: the
  recent policies), and the share of starts whose episode survives the ``--horizon``
  steps that follow (all starts: the ones imagination is drawn from; newer half).
- **stored actions**: ``--segments`` starts drawn as the controller's are (at least
  ``context - 1`` earlier steps in their episode; ``--newer``: from the newer half only;
  ``--where FEATURE LOW HIGH``: only where a vector observation's feature lies in a range,
  e.g. the rare states just before a failure);
  the world model primed with the ``context`` real blocks ending at the start rolls out
  ``horizon`` steps under the stored actions (**open loop**: its own predicted
  observations after the context), and predicts the same real blocks with every earlier
  one real (**teacher forced**). Per step: the mean p(d_t) of both beside the stored
  termination rate on the same steps (steps past an episode's end are left out), and the
  share of predicted observation tokens equal to the stored ones (open loop; the first
  step is a one-step prediction from real blocks). A teacher-forced p(d) near the stored
  rate with an open-loop p(d) that grows with ``t`` means the imagined observations drift
  into states that end episodes; a teacher-forced p(d) far above it means the
  termination head itself overpredicts.
- **imagination**: ``--segments`` controller batches' rollouts exactly as the controller
  trains on them (its policy, the run's horizon), and from the same world-model contexts
  rollouts of actors that ignore the observation (uniform random; each action held):
  p(d_t) per step over every rollout and over the rollouts with no sampled termination
  before ``t``, and the mean chance to survive the horizon, beside the replay's. A world
  model the controller can learn from ends the held actions' episodes sooner than the
  random ones', and those sooner than the policy's (where the policy has learnt); equal
  survival for all means the imagined outcome does not depend on the actions.

Prints readable lines, then as the LAST line one JSON object: ``context``, ``horizon``,
``replay`` {``steps``, ``terminal_steps``, ``rate``, ``rate_newer``, ``survival``,
``survival_newer``}, ``stored_actions`` {``segments``, ``count``, ``rate``, ``p_open``,
``p_teacher``, ``token_agreement`` {modality: per step}, ``where``, ``pool`` (the starts
matching it), ``survival`` (the chosen starts' stored survival)} (lists: one value per step),
``imagination`` {``rollouts``, and per actor (``policy``, ``random``, ``held <action>``):
``p``, ``p_alive``, ``survival``}.

A run logs the imagination's two means too: ``controller/done_prob`` (every imagined step)
and ``controller/done_prob_alive`` (the steps the loss counts).
"""

from __future__ import annotations

import json

import numpy as np
import torch

from _probe import load_probed_run, probe_parser
from simulus.nn.returns import alive_mask
from simulus.schedule import PlanStep


def context_starts(buffer, context: int, newer: bool) -> np.ndarray:
    """Stored steps with at least ``context - 1`` earlier steps in their episode (where an
    imagination may start; ``newer``: the replay's newer half only)."""
    starts = buffer.steps_with_history(context - 1)
    return starts[starts >= len(buffer) // 2] if newer else starts


def select_where(buffer, starts: np.ndarray, where: list) -> np.ndarray:
    """The ``starts`` whose vector observation has feature ``f`` in ``[low, high)`` for every
    ``(f, low, high)`` of ``where`` (strings, as argparse gives them, or numbers)."""
    if not where:
        return starts
    if "obs/vector" not in buffer.data:
        raise SystemExit("termination_probe: --where selects on the vector observation's features; this run has "
                         f"no vector observation (its observations: {sorted(k[4:] for k in buffer.data if k.startswith('obs/'))})")
    vector = buffer.data["obs/vector"]
    keep = np.ones(starts.size, dtype=bool)
    for feature, low, high in where:
        f = int(feature)
        if not 0 <= f < vector.shape[-1]:
            raise SystemExit(f"termination_probe: --where feature {f} is out of range: the vector has {vector.shape[-1]} features")
        values = np.asarray(vector[starts, f], dtype=np.float64)
        keep &= (values >= float(low)) & (values < float(high))
    if not keep.any():
        raise SystemExit(f"termination_probe: no stored start matches --where {where}")
    return starts[keep]


def survival(buffer, starts: np.ndarray, horizon: int) -> float:
    """Share of ``starts`` whose episode does not terminate within the ``horizon`` steps
    ``s .. s + horizon - 1`` (an open episode, or one cut by a time limit, survives)."""
    n = len(buffer)
    end = buffer.episode_end(starts)
    terminated = np.asarray(buffer.data["terminated"][:n], dtype=bool)
    ends_inside = (end <= starts + horizon - 1) & terminated[end]
    return float(1.0 - ends_inside.mean()) if starts.size else float("nan")


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> list[float | None]:
    """Per column (step) mean of ``x`` (B, T) over the rows where ``mask`` (B, T) holds."""
    count = mask.sum(0)
    total = (x * mask).sum(0)
    return [round(float(t / c), 5) if c > 0 else None for t, c in zip(total, count)]


@torch.no_grad()
def stored_actions(agent, buffer, starts: np.ndarray, context: int, horizon: int, chunk: int = 64) -> dict:
    """Open loop and teacher forcing of the ``horizon`` steps after each start (see the module doc)."""
    wm_module = agent.world_model
    world = wm_module.world
    rows: dict[str, list] = {"p_open": [], "p_teacher": [], "real": [], "valid": [], "agree": [], "agree_valid": []}
    for i in range(0, len(starts), chunk):
        s = starts[i:i + chunk]
        seg = buffer.segments(s - (context - 1), context + horizon)  # blocks up to o_(H): H + 1 after the context's last
        obs_tokens, act_tokens, _, terminated, mask, codebook = wm_module.inputs(seg)
        first = context - 1  # block index of o_0
        # teacher forced: every block real; d_t at block first + t
        _, p_teacher = wm_module.net.predict_blocks({k: v[:, :-1] for k, v in obs_tokens.items()}, act_tokens[:, :-1],
                                                    codebook)
        # open loop: real blocks up to o_0, then the model's own observations
        o_0 = world.start(obs_tokens, act_tokens, context, at=first)
        steps = list(world.rollout(o_0, lambda t, _obs: act_tokens[:, first + t], horizon))
        rows["p_open"].append(torch.stack([st.done_prob.float() for st in steps], 1))
        rows["p_teacher"].append(p_teacher[:, first:first + horizon].float())
        rows["real"].append(terminated[:, first:first + horizon].float())
        rows["valid"].append(mask[:, first:first + horizon].float())
        agree = {}
        for k, real in obs_tokens.items():
            predicted = torch.stack([st.obs_tokens[k] for st in steps], 1)  # o_1 .. o_H
            target = real[:, first + 1:first + 1 + horizon]
            agree[k] = (predicted == target).flatten(2).float().mean(-1)
        rows["agree"].append(agree)
        # o_(t+1) is a stored observation only when step t is inside the episode and not its last
        rows["agree_valid"].append(mask[:, first + 1:first + 1 + horizon].float())
    cat = {k: torch.cat(v) for k, v in rows.items() if k != "agree"}
    valid = cat["valid"]
    return {"segments": int(len(starts)), "count": [int(c) for c in valid.sum(0)],
            "rate": masked_mean(cat["real"], valid),
            "p_open": masked_mean(cat["p_open"], valid), "p_teacher": masked_mean(cat["p_teacher"], valid),
            "token_agreement": {k: masked_mean(torch.cat([a[k] for a in rows["agree"]]), cat["agree_valid"])
                                for k in rows["agree"][0]}}


def fixed_actors(tokenizer) -> dict:
    """Actors that ignore the observation, name -> f(batch size) -> level indices for one step
    (as the controller samples them): uniform random, and each discrete action held (each
    continuous action held at -1 and at +1 in every dimension)."""
    spec = tokenizer.spec
    if tokenizer.continuous:
        actors = {"random": lambda b: torch.randint(tokenizer.levels, (b, spec.n))}
        actors.update({f"held {v:+d}": (lambda b, i=i: torch.full((b, spec.n), i))
                       for v, i in ((-1, 0), (1, tokenizer.levels - 1))})
        return actors
    return {"random": lambda b: torch.randint(spec.n, (b,)),
            **{f"held {k}": (lambda b, k=k: torch.full((b,), k)) for k in range(spec.n)}}


def summarize(p: torch.Tensor) -> dict:
    """Per-step p(d_t) over every rollout and over the not-yet-ended ones (terminations sampled
    from ``p``), and the chance to survive the horizon."""
    alive = alive_mask(torch.bernoulli(p))
    return {"p": [round(float(x), 5) for x in p.mean(0)], "p_alive": masked_mean(p, alive),
            "survival": round(float(torch.prod(1 - p, 1).mean()), 5)}


@torch.no_grad()
def imagination(agent, dm, rollouts: int, batch_size: int = 64, fixed: bool = True) -> dict:
    """The controller's own rollouts from its own batches, and (``fixed``) rollouts of
    :func:`fixed_actors` from the same world-model contexts (see the module doc)."""
    module = agent.controller
    world, context, horizon = module.world, module.world.world_model.cfg.context, module.imagination.horizon
    actors = fixed_actors(world.action_tokenizer) if fixed else {}
    probs: dict[str, list] = {"policy": [], **{name: [] for name in actors}}
    for done in range(0, rollouts, batch_size):
        batch = dm.sample(PlanStep("controller", batch_size=min(batch_size, rollouts - done)))
        probs["policy"].append(module.rollout(batch).done_prob.float())
        if not actors:
            continue
        tokens = world.encode(batch["obs"], batch.get("obs_tokens"))
        action_tokens = world.action_tokens(batch["actions"])
        b = batch["mask"].shape[0]
        for name, pick in actors.items():
            o_0 = world.start(tokens, action_tokens, context)
            steps = world.rollout(o_0, lambda t, _obs: world.action_tokenizer.index_to_tokens(pick(b)), horizon)
            probs[name].append(torch.stack([st.done_prob.float() for st in steps], 1))
    out = {name: summarize(torch.cat(p)) for name, p in probs.items()}
    return {"rollouts": int(sum(len(p) for p in probs["policy"])), **out}


def fmt(values) -> str:
    return " ".join("  -  " if v is None else f"{v:.3f}" for v in values)


def main(argv: list[str] | None = None) -> dict:
    p = probe_parser(__doc__)
    p.add_argument("--segments", type=int, default=256, help="starts probed, and imagined rollouts (default 256)")
    p.add_argument("--horizon", type=int, default=None, help="rollout steps (default: the run's imagination horizon)")
    p.add_argument("--newer", action="store_true", help="draw the stored-action starts from the replay's newer half")
    p.add_argument("--where", nargs=3, action="append", metavar=("FEATURE", "LOW", "HIGH"), default=[],
                   help="draw the stored-action starts only where the vector observation's FEATURE (an index) lies in "
                        "[LOW, HIGH); repeat to require several (e.g. CartPole's cart near the right end, moving "
                        "outward: --where 0 2.0 2.4 --where 1 0 inf)")
    args, overrides = p.parse_known_args(argv)  # the rest: the run's config overrides, e.g. --model.x 1
    agent, dm = load_probed_run("termination_probe", args, overrides)
    torch.manual_seed(args.seed)
    dm.buffer.generator.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    buffer = dm.buffer
    context = agent.world_model.world.world_model.cfg.context
    horizon = args.horizon or agent.controller.imagination.horizon
    out: dict = {"context": context, "horizon": horizon}

    n = len(buffer)
    terminated = np.asarray(buffer.data["terminated"][:n], dtype=bool)
    every, newer = context_starts(buffer, context, False), context_starts(buffer, context, True)
    if every.size == 0:
        raise SystemExit(f"termination_probe: no stored step has the {context - 1} earlier steps in its episode "
                         "that a world-model context needs; probe a longer run")
    out["replay"] = {"steps": n, "terminal_steps": int(terminated.sum()), "rate": round(float(terminated.mean()), 5),
                     "rate_newer": round(float(terminated[n // 2:].mean()), 5),
                     "survival": round(survival(buffer, every, horizon), 5),
                     "survival_newer": round(survival(buffer, newer, horizon), 5)}
    pool = newer if args.newer and newer.size else every
    pool = select_where(buffer, pool, args.where)
    starts = np.sort(rng.choice(pool, min(args.segments, pool.size), replace=False))
    out["stored_actions"] = stored_actions(agent, buffer, starts, context, horizon)
    out["stored_actions"].update(where=[[int(f), float(lo), float(hi)] for f, lo, hi in args.where],
                                 pool=int(pool.size), survival=round(survival(buffer, starts, horizon), 5))
    out["imagination"] = imagination(agent, dm, args.segments)

    r, s, im = out["replay"], out["stored_actions"], out["imagination"]
    print(f"replay: {r['steps']} steps, {r['terminal_steps']} terminal; termination rate {r['rate']:.4f} "
          f"(newer half {r['rate_newer']:.4f}); a start survives {horizon} steps: {r['survival']:.3f} "
          f"(newer half {r['survival_newer']:.3f})")
    chosen = f", of {s['pool']} where {args.where}" if args.where else ""
    print(f"stored actions ({s['segments']} starts{', newer half' if args.newer else ''}{chosen}; context {context}; "
          f"stored {horizon}-step survival {s['survival']:.3f}), per step t:")
    print(f"  stored termination rate:  {fmt(s['rate'])}")
    print(f"  p(d_t) teacher forced:    {fmt(s['p_teacher'])}")
    print(f"  p(d_t) open loop:         {fmt(s['p_open'])}")
    for k, agreement in s["token_agreement"].items():
        print(f"  {k} tokens equal stored:  {fmt(agreement)}")
    print(f"imagination ({im['rollouts']} rollouts from the controller's batches), per step t:")
    for name, a in im.items():
        if name == "rollouts":
            continue
        print(f"  {name:>8}: p(d_t) {fmt(a['p'])}")
        print(f"  {'':>8}  not yet ended {fmt(a['p_alive'])}; survives {horizon} steps: {a['survival']:.3f}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
