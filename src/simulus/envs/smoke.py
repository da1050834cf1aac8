"""A tiny multi-modal grid world for smoke tests (no JAX, no simulator).

:class:`MultiModalSmokeEnv` exercises every non-image modality of the
interface contract at once, runs thousands of steps per second, and is
learnable: an agent that walks to the goal, picks up coins and avoids traps
and walls scores more than a random one.

World: a ``size x size`` board (5 x 5 by default) with the agent, a goal,
``num_walls`` walls, ``num_coins`` coins and ``num_traps`` traps on distinct
cells, drawn from the environment's seeded generator at every reset, always
with the goal reachable from the agent.

Observation (``Dict``, in :data:`simulus.spec.MODALITY_ORDER`):

``"vector"``: float32 ``(3,)``
    ``[(goal_row - agent_row) / (size - 1), (goal_col - agent_col) / (size - 1),
    t / max_steps]``.
``"categorical"``: int64 ``(2,)``, vocabularies ``(3, 5)``
    the outcome of the last step (0 moved or stayed, 1 bumped into a wall or
    the border, 2 picked up a coin) and the elapsed-time bucket
    ``min(4, 5 * t // max_steps)``.
``"grid"``: int64 ``(size, size, 2)``, vocabularies ``(4, 3)``
    channel 0: 0 empty, 1 wall, 2 goal, 3 agent; channel 1: 0 nothing,
    1 coin, 2 trap.

Actions: ``Discrete(4)`` (0 up, 1 down, 2 left, 3 right), or with
``continuous_actions=True`` a ``Box(-1, 1, (2,))`` ``(d_row, d_col)``: the agent
moves one cell along the axis of larger magnitude, in its sign's direction, or
stays if both magnitudes are below 0.25.

Rewards: +1 for reaching the goal (the episode terminates), +0.3 per coin,
-0.3 for stepping onto a trap (traps stay), -0.05 for bumping, -0.01 per step.
Episodes are truncated after ``max_steps`` steps (50 by default).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = ["SMOKE_ENV_ID", "MultiModalSmokeEnv", "register_smoke_envs"]

#: Gymnasium id under which :func:`register_smoke_envs` registers the env.
SMOKE_ENV_ID = "simulus/MultiModalSmoke-v0"

EMPTY, WALL, GOAL, AGENT = 0, 1, 2, 3
NOTHING, COIN, TRAP = 0, 1, 2
MOVED, BUMPED, PICKED_COIN = 0, 1, 2
NUM_TIME_BUCKETS = 5

#: Discrete action -> (d_row, d_col).
_MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)

GOAL_REWARD = 1.0
COIN_REWARD = 0.3
TRAP_REWARD = -0.3
BUMP_REWARD = -0.05
STEP_REWARD = -0.01


class MultiModalSmokeEnv(gym.Env):
    """Seedable grid world with ``vector``, ``categorical`` and ``grid`` observations.

    Args:
        size: side of the square board (at least 3).
        max_steps: steps after which an episode is truncated.
        num_walls, num_coins, num_traps: objects placed at every reset.
        continuous_actions: use ``Box(-1, 1, (2,))`` actions instead of
            ``Discrete(4)``.
        render_mode: ``None`` or ``"ansi"`` (a text picture of the board).
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self,
        size: int = 5,
        max_steps: int = 50,
        *,
        num_walls: int = 2,
        num_coins: int = 2,
        num_traps: int = 1,
        continuous_actions: bool = False,
        render_mode: str | None = None,
    ) -> None:
        if size < 3:
            raise ValueError(f"size must be >= 3, got {size}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if min(num_walls, num_coins, num_traps) < 0 or 2 + num_walls + num_coins + num_traps > size * size:
            raise ValueError("object counts must be non-negative and fit on the board with the agent and the goal")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"unsupported render_mode {render_mode!r}")
        self.size = int(size)
        self.max_steps = int(max_steps)
        self.num_walls, self.num_coins, self.num_traps = int(num_walls), int(num_coins), int(num_traps)
        self.continuous_actions = bool(continuous_actions)
        self.render_mode = render_mode

        grid_nvec = np.empty((self.size, self.size, 2), dtype=np.int64)
        grid_nvec[..., 0], grid_nvec[..., 1] = 4, 3
        self.observation_space = spaces.Dict(
            OrderedDict(
                vector=spaces.Box(-np.inf, np.inf, (3,), np.float32),
                categorical=spaces.MultiDiscrete(np.array([3, NUM_TIME_BUCKETS], dtype=np.int64)),
                grid=spaces.MultiDiscrete(grid_nvec),
            )
        )
        if self.continuous_actions:
            self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        else:
            self.action_space = spaces.Discrete(4)

        self._walls = np.zeros((self.size, self.size), dtype=bool)
        self._items = np.zeros((self.size, self.size), dtype=np.int64)
        self._agent = np.zeros(2, dtype=np.int64)
        self._goal = np.zeros(2, dtype=np.int64)
        self._t = 0
        self._outcome = MOVED
        self._done = True

    # --------------------------------------------------------------- layout
    def _reachable(self, start: np.ndarray, target: np.ndarray) -> bool:
        """Breadth-first search on the free cells."""
        seen = np.zeros_like(self._walls)
        queue = deque([tuple(start)])
        seen[tuple(start)] = True
        while queue:
            cell = queue.popleft()
            if cell == tuple(target):
                return True
            for d_row, d_col in _MOVES:
                nxt = (cell[0] + d_row, cell[1] + d_col)
                if 0 <= nxt[0] < self.size and 0 <= nxt[1] < self.size and not seen[nxt] and not self._walls[nxt]:
                    seen[nxt] = True
                    queue.append(nxt)
        return False

    def _new_layout(self) -> None:
        """Place all objects on distinct cells, redrawing until the goal is reachable."""
        n_objects = 2 + self.num_walls + self.num_coins + self.num_traps
        while True:
            flat = self.np_random.choice(self.size * self.size, size=n_objects, replace=False)
            cells = np.stack(np.unravel_index(flat, (self.size, self.size)), axis=1)
            self._agent, self._goal = cells[0].copy(), cells[1].copy()
            nw, nc = self.num_walls, self.num_coins
            walls, coins, traps = cells[2 : 2 + nw], cells[2 + nw : 2 + nw + nc], cells[2 + nw + nc :]
            self._walls[:] = False
            self._walls[walls[:, 0], walls[:, 1]] = True
            self._items[:] = NOTHING
            self._items[coins[:, 0], coins[:, 1]] = COIN
            self._items[traps[:, 0], traps[:, 1]] = TRAP
            if self._reachable(self._agent, self._goal):
                return

    # ---------------------------------------------------------- observation
    def _observation(self) -> dict[str, np.ndarray]:
        board = np.where(self._walls, WALL, EMPTY).astype(np.int64)
        board[tuple(self._goal)] = GOAL
        board[tuple(self._agent)] = AGENT
        grid = np.stack([board, self._items], axis=-1)
        scale = self.size - 1
        vector = np.array(
            [
                (self._goal[0] - self._agent[0]) / scale,
                (self._goal[1] - self._agent[1]) / scale,
                self._t / self.max_steps,
            ],
            dtype=np.float32,
        )
        bucket = min(NUM_TIME_BUCKETS - 1, NUM_TIME_BUCKETS * self._t // self.max_steps)
        categorical = np.array([self._outcome, bucket], dtype=np.int64)
        return {"vector": vector, "categorical": categorical, "grid": grid}

    def _move_of(self, action: Any) -> np.ndarray:
        """Translate an action into a (d_row, d_col) step."""
        if self.continuous_actions:
            a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
            axis = int(np.argmax(np.abs(a)))
            if abs(a[axis]) < 0.25:
                return np.zeros(2, dtype=np.int64)
            move = np.zeros(2, dtype=np.int64)
            move[axis] = 1 if a[axis] > 0 else -1
            return move
        action = int(action)
        if not 0 <= action < len(_MOVES):
            raise ValueError(f"action must be in [0, {len(_MOVES)}), got {action}")
        return _MOVES[action]

    # ------------------------------------------------------------ gymnasium
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new board from the (optionally re-seeded) generator."""
        super().reset(seed=seed)
        self._new_layout()
        self._t = 0
        self._outcome = MOVED
        self._done = False
        return self._observation(), {}

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Move the agent one cell (or not) and score the result."""
        if self._done:
            raise RuntimeError("call reset() before step() (the episode is over or never started)")
        move = self._move_of(action)
        reward = STEP_REWARD
        target = self._agent + move
        inside = bool(np.all((target >= 0) & (target < self.size)))
        if move.any() and (not inside or self._walls[tuple(target)]):
            self._outcome = BUMPED
            reward += BUMP_REWARD
        else:
            self._agent = target
            self._outcome = MOVED
            item = self._items[tuple(target)]
            if item == COIN and move.any():
                self._items[tuple(target)] = NOTHING
                self._outcome = PICKED_COIN
                reward += COIN_REWARD
            elif item == TRAP and move.any():
                reward += TRAP_REWARD
        self._t += 1
        terminated = bool(np.array_equal(self._agent, self._goal))
        if terminated:
            reward += GOAL_REWARD
        truncated = not terminated and self._t >= self.max_steps
        self._done = terminated or truncated
        return self._observation(), float(reward), terminated, truncated, {}

    def render(self) -> str | None:
        """Text picture of the board (``render_mode="ansi"``): ``A`` agent, ``G`` goal, ``#`` wall, ``c`` coin, ``x`` trap."""
        if self.render_mode != "ansi":
            return None
        symbols = {EMPTY: ".", WALL: "#", GOAL: "G", AGENT: "A"}
        grid = self._observation()["grid"]
        rows = []
        for row in grid:
            chars = []
            for board, item in row:
                char = symbols[int(board)]
                if char == "." and item != NOTHING:
                    char = "c" if item == COIN else "x"
                chars.append(char)
            rows.append("".join(chars))
        return "\n".join(rows)


def register_smoke_envs() -> None:
    """Register :class:`MultiModalSmokeEnv` as ``"simulus/MultiModalSmoke-v0"`` (idempotent).

    ``gymnasium.make(SMOKE_ENV_ID, continuous_actions=True)`` etc. pass keyword
    arguments through to the constructor. The env truncates episodes itself,
    so no ``TimeLimit`` wrapper is added.
    """
    if SMOKE_ENV_ID in gym.registry:
        return
    gym.register(id=SMOKE_ENV_ID, entry_point=f"{__name__}:MultiModalSmokeEnv")
