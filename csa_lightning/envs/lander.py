"""Goal-randomised Lunar Lander (the task of "To the Noise and Back" and the CSA paper).

`GoalLunarLander` subclasses gymnasium's stock `LunarLander` (continuous actions only). The stock
code builds its terrain inline in `reset()` (there is no separate terrain method to override),
with the pad fixed at the centre chunks. We therefore let the stock `reset()` run unchanged and
then rebuild only the terrain body (`self.moon`) around a random pad:

* 11 terrain chunks, ``chunk_x[i] = W / (CHUNKS - 1) * i`` with ``W = VIEWPORT_W / SCALE = 20``;
* pad chunk ``c`` drawn uniformly from 1..9 with the env's own ``np_random`` (so
  ``reset(seed=s)`` fixes the pad); the pad spans ``chunk_x[c-1] .. chunk_x[c+1]`` at
  ``y = H / 4`` (the stock pad height, so the stock observation's y stays "height above the pad");
* raw heights ``c-2 .. c+2`` are set to the pad height before the stock 3-point smoothing, exactly
  like the stock code flattens the centre (index ``c-2 = -1`` wraps to the spare 12th height,
  which is what the stock smoothing reads for chunk 0);
* ``helipad_x1 / helipad_x2 / helipad_y`` are updated, so `render()` draws the flags at the pad.

The initial lander state is unchanged from stock (spawned at the top centre with a random push).
The first physics step taken inside the stock `reset()` still sees the stock terrain; the lander
is then ~6.7 m above the highest possible terrain, so this has no effect.

Observation: ``{"observation": float32[8] (stock), "goal": float32[1]}`` where goal is the pad
centre in the units of the stock observation's x, ``(chunk_x[c] - W/2) / (W/2) = (c - 5) / 5``.

Episode end (checked in this order after every step):

* crash: ``self.game_over`` (the lander body touched the ground) or ``|obs x| >= 1``
  -> terminated, ``info["crash"]``. Taken from ``game_over``, never from the reward: the stock step
  overwrites the crash reward -100 by +100 when the (crashed) body falls asleep in the same step.
* success: the lander is at rest (``not self.lander.awake``) with its body x between the flags
  -> terminated, ``info["success"]``.
* landed off the pad: at rest outside the flags -> terminated, ``info["landed_off_pad"]``
  (neither success nor crash).
* timeout: ``max_episode_steps`` steps without any of the above -> truncated,
  ``info["timeout"]``.

Rewards are the stock ones (note: the stock shaping term rewards closeness to x = 0, the stock
pad, not to the randomised pad).

Registered (on import of `csa_lightning.envs`) as ``csa/GoalLunarLander-v0`` without a gymnasium
TimeLimit: the env enforces ``max_episode_steps`` itself so that the timeout is visible in `info`.
(``gym.make(..., max_episode_steps=N)`` would add a TimeLimit wrapper that truncates at N without
setting ``info["timeout"]``; construct the class or `LanderBatchedEnv` to change the limit.)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from Box2D.b2 import edgeShape
from gymnasium import spaces
from gymnasium.envs.box2d.lunar_lander import SCALE, VIEWPORT_H, VIEWPORT_W, LunarLander
from gymnasium.utils import EzPickle

from csa_lightning.envs.base import BatchedEnvBase, EnvSpec

ENV_ID = "csa/GoalLunarLander-v0"
CHUNKS = 11
MIN_PAD_CHUNK = 1
MAX_PAD_CHUNK = CHUNKS - 2  # 9
W = VIEWPORT_W / SCALE  # 20
H = VIEWPORT_H / SCALE  # 13.33
OUTCOME_KEYS = ("success", "crash", "timeout", "landed_off_pad")


def pad_chunk_to_goal(chunk: int) -> float:
    """Normalised pad-centre x (units of the stock observation's x) for pad chunk `chunk`."""
    chunk_x = W / (CHUNKS - 1) * chunk
    return (chunk_x - W / 2) / (W / 2)


class GoalLunarLander(LunarLander):
    """Continuous Lunar Lander with a seeded random landing pad; see the module docstring."""

    def __init__(
        self,
        render_mode: str | None = None,
        max_episode_steps: int = 1000,
        gravity: float = -10.0,
        enable_wind: bool = False,
        wind_power: float = 15.0,
        turbulence_power: float = 1.5,
    ):
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        wind = dict(enable_wind=enable_wind, wind_power=wind_power, turbulence_power=turbulence_power)
        super().__init__(render_mode=render_mode, continuous=True, gravity=gravity, **wind)
        # The stock EzPickle args follow the stock signature; record ours instead.
        EzPickle.__init__(self, render_mode, max_episode_steps, gravity, enable_wind, wind_power, turbulence_power)
        self.max_episode_steps = int(max_episode_steps)
        self.observation_space = spaces.Dict(
            {
                "observation": self.observation_space,  # the stock Box(8,)
                "goal": spaces.Box(-1.0, 1.0, (1,), dtype=np.float32),
            }
        )
        self.pad_chunk: int | None = None
        self.goal = np.zeros(1, dtype=np.float32)
        self.elapsed_steps = 0
        self._in_stock_reset = False
        self._outcome = dict.fromkeys(OUTCOME_KEYS, False)

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Stock reset, then rebuild the terrain around a random pad.

        ``options={"pad_chunk": c}`` forces the pad chunk (1..9); the random draw still happens so
        the rest of the episode's random stream is the same as without the option.
        """
        self._in_stock_reset = True
        try:
            state, _ = super().reset(seed=seed, options=options)
        finally:
            self._in_stock_reset = False
        chunk = int(self.np_random.integers(MIN_PAD_CHUNK, MAX_PAD_CHUNK + 1))
        if options and options.get("pad_chunk") is not None:
            chunk = int(options["pad_chunk"])
            if not MIN_PAD_CHUNK <= chunk <= MAX_PAD_CHUNK:
                raise ValueError(f"pad_chunk must be in {MIN_PAD_CHUNK}..{MAX_PAD_CHUNK}, got {chunk}")
        self._build_terrain(chunk)
        self.elapsed_steps = 0
        self._outcome = dict.fromkeys(OUTCOME_KEYS, False)
        info: dict[str, Any] = dict(self._outcome)
        info["pad_chunk"] = chunk
        if self.render_mode == "human":
            self.render()
        return self._obs(state), info

    def _build_terrain(self, chunk: int) -> None:
        """Replace the stock terrain body by one flattened around pad chunk `chunk`."""
        height = self.np_random.uniform(0, H / 2, size=(CHUNKS + 1,))
        chunk_x = [W / (CHUNKS - 1) * i for i in range(CHUNKS)]
        self.pad_chunk = chunk
        self.helipad_x1 = chunk_x[chunk - 1]
        self.helipad_x2 = chunk_x[chunk + 1]
        self.helipad_y = H / 4  # the stock value; the observation's y is measured from it
        for i in range(chunk - 2, chunk + 3):  # chunk - 2 == -1 wraps like the stock smoothing
            height[i] = self.helipad_y
        smooth_y = [0.33 * (height[i - 1] + height[i] + height[i + 1]) for i in range(CHUNKS)]

        self.world.DestroyBody(self.moon)
        self.moon = self.world.CreateStaticBody(
            shapes=edgeShape(vertices=[(0, 0), (W, 0)])
        )
        self.sky_polys = []
        for i in range(CHUNKS - 1):
            p1 = (chunk_x[i], smooth_y[i])
            p2 = (chunk_x[i + 1], smooth_y[i + 1])
            self.moon.CreateEdgeFixture(vertices=[p1, p2], density=0, friction=0.1)
            self.sky_polys.append([p1, p2, (p2[0], H), (p1[0], H)])
        self.moon.color1 = (0.0, 0.0, 0.0)
        self.moon.color2 = (0.0, 0.0, 0.0)
        self.goal = np.array([pad_chunk_to_goal(chunk)], dtype=np.float32)

    # ------------------------------------------------------------------- step
    def step(self, action):
        if self._in_stock_reset:  # the stock reset() takes one zero-action step
            return super().step(action)
        state, reward, _, _, _ = super().step(np.asarray(action, dtype=np.float32))
        self.elapsed_steps += 1
        crash = bool(self.game_over or abs(state[0]) >= 1.0)
        at_rest = not self.lander.awake
        on_pad = self.helipad_x1 <= self.lander.position.x <= self.helipad_x2
        success = (not crash) and at_rest and on_pad
        off_pad = (not crash) and at_rest and not on_pad
        terminated = crash or at_rest
        truncated = (not terminated) and self.elapsed_steps >= self.max_episode_steps
        self._outcome = {
            "success": success,
            "crash": crash,
            "timeout": truncated,
            "landed_off_pad": off_pad,
        }
        return self._obs(state), float(reward), terminated, truncated, dict(self._outcome)

    def _obs(self, state: np.ndarray) -> dict[str, np.ndarray]:
        return {"observation": np.asarray(state, dtype=np.float32), "goal": self.goal.copy()}


def register_goal_lunar_lander() -> None:
    """Register `ENV_ID` with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="csa_lightning.envs.lander:GoalLunarLander")


# ------------------------------------------------------------------------------ batched runner
def lander_spec(max_episode_steps: int = 1000) -> EnvSpec:
    return EnvSpec(
        name="lander",
        state_dim=8,
        goal_dim=1,
        action_dim=2,
        action_low=(-1.0, -1.0),
        action_high=(1.0, 1.0),
        max_episode_steps=int(max_episode_steps),
    )


class LanderBatchedEnv(BatchedEnvBase):
    """`BatchedEnv` over `num_envs` independent `GoalLunarLander` instances (stepped in a loop).

    Envs whose episode ended ignore their action, keep their final observation, and report
    reward 0 and done True; the outcome arrays in `info` are sticky until that env is reset
    (`BatchedEnvBase`). `info` holds bool arrays ``success``, ``crash``, ``timeout``,
    ``landed_off_pad`` and the int array ``elapsed_steps`` (episode length so far).
    """

    outcome_keys = OUTCOME_KEYS  # exclusive by construction (GoalLunarLander.step)

    def __init__(self, num_envs: int, max_episode_steps: int = 1000, render_mode: str | None = None):
        super().__init__(num_envs, lander_spec(max_episode_steps))
        self.envs = [
            GoalLunarLander(render_mode=render_mode, max_episode_steps=max_episode_steps)
            for _ in range(self.num_envs)
        ]

    def _reset_envs(self, env_ids: list[int], seeds: list[int]) -> None:
        for i, seed in zip(env_ids, seeds):
            obs, _ = self.envs[i].reset(seed=seed)
            self._set_obs(i, **obs)

    def _step_envs(self, actions: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        reward = np.zeros(active.size, dtype=np.float32)
        terminal = {k: np.zeros(active.size, dtype=bool) for k in self._terminal_keys}
        for j, i in enumerate(active):
            obs, reward[j], _, _, info = self.envs[i].step(actions[i])
            self._set_obs(i, observation=obs["observation"])
            for k in terminal:
                terminal[k][j] = info[k]
        return reward, terminal

    def render(self, index: int = 0):
        return self.envs[index].render()

    def close(self) -> None:
        for env in self.envs:
            env.close()
