"""Test-time episodes: the policy in eval mode, several environments in lockstep,
exactly the requested number of episodes."""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np

from ..envs.spaces import check_step


DEFAULT_STEP_CAP = 100_000
"""Test-episode cap for an environment with no time limit of its own."""


def episode_limit(env) -> int | None:
    """The env's own episode limit in steps (gymnasium's TimeLimit, or the protocol
    wrappers' ``max_episode_steps``), or None when it has none."""
    spec = getattr(env, "spec", None)
    limit = getattr(spec, "max_episode_steps", None)
    for source in (env, env.unwrapped):
        if limit is None:  # the protocol wrappers' own limits (Atari, DMC, the smoke env's max_steps)
            limit = getattr(source, "max_episode_steps", None) or getattr(source, "max_steps", None)
    return int(limit) if limit else None


def run_episodes(agent, make_env: Callable[[int], object], episodes: int, num_envs: int = 8,
                 temperature: float = 0.5, seed: int = 0, max_steps: int | None = None,
                 should_stop: Callable[[], bool] | None = None) -> list[float]:
    """Return the (raw, unclipped) returns of exactly ``episodes`` test episodes.

    ``make_env(seed)`` builds one test-time environment. ``num_envs`` of them run in
    lockstep and share one batched policy call per step; an environment starts a new
    episode only while fewer than ``episodes`` have been started, so the count is
    exact whatever ``num_envs`` is. Episodes are assigned to environments in the
    order they start, so the result does not depend on which finishes first.
    """
    if episodes < 1:
        return []
    n = min(num_envs, episodes)
    envs = [make_env(seed + i) for i in range(n)]
    if max_steps is None and episode_limit(envs[0]) is None:
        warnings.warn(f"the test environment has no episode time limit and no max_episode_steps was set: test episodes "
                      f"stop after {DEFAULT_STEP_CAP} steps (EvaluationCallback max_episode_steps sets another cap)",
                      UserWarning, stacklevel=2)
        max_steps = DEFAULT_STEP_CAP
    was_training = agent.training
    agent.eval()
    policy = agent.policy(temperature=temperature, epsilon=0.0, seed=seed)
    returns: list[float] = []
    try:
        obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]
        started = n
        active = list(range(n))
        totals = np.zeros(n)
        steps = np.zeros(n, dtype=np.int64)
        policy.reset()
        while active:
            if should_stop is not None and should_stop():  # a SIGTERM: stop now, nothing to save here
                from lightning.pytorch.utilities.exceptions import SIGTERMException

                from ..entry import SIGTERM_EXIT

                raise SIGTERMException(SIGTERM_EXIT)
            batch = {k: np.stack([obs[i][k] for i in active]) for k in obs[active[0]]}
            actions = policy.act_batch(batch)
            # the policy's state rows follow ``active``; keep them aligned when envs stop
            still = []
            for row, i in enumerate(active):
                o, r, term, trunc, info = envs[i].step(actions[row])
                check_step(envs[i], o, info.get("raw_reward", r), int(steps[i]) + 1)
                totals[i] += float(info.get("raw_reward", r))
                steps[i] += 1
                done = term or trunc or (max_steps is not None and steps[i] >= max_steps)
                if not done:
                    obs[i] = o
                    still.append(row)
                    continue
                returns.append(float(totals[i]))
                if started < episodes:
                    started += 1
                    obs[i], _ = envs[i].reset()
                    totals[i], steps[i] = 0.0, 0
                    policy.reset(row)
                    still.append(row)
            if len(still) < len(active):
                policy.keep_rows(still)
                active = [active[r] for r in still]
    finally:
        agent.train(was_training)
        for env in envs:
            env.close()
    return returns
