"""ManiSkill 3 tasks (PegInsertionSide-v1 "peg", PlugCharger-v1 "charger") behind `BatchedEnv`.

Observations (``obs_mode="state"``, control mode ``pd_ee_delta_pose``, action float32[7] in [-1, 1]):

* ``"observation"``: ManiSkill's flat state observation, what the copilot sees.
  peg: 43 = qpos 9 + qvel 9 + tcp_pose 7 + peg_pose 7 + peg_half_size 3 + box_hole_pose 7
  + box_hole_radius 1; charger: 46 = qpos 9 + qvel 9 + tcp_pose 7 + charger_pose 7
  + receptacle_pose 7 + goal_pose 7. Both already contain the goal (hole / receptacle pose), so
* ``"goal"``: float32[B, 0] (``goal_dim == 0``).
* ``"privileged"``: float32[B, 40], the fixed-layout simulator state read by the scripted experts;
  the layout is defined (and documented) once, in `csa_lightning.envs.maniskill_privileged`.

Episode outcome (checked after every step, in this order; sticky until the env is reset):

* ``success``: ManiSkill's ``info["success"]`` (peg head inside the hole past its mid-depth /
  plug within 5 mm and 0.2 rad of the goal); ends the episode.
* ``crash``: the object fell off the table (its centre below z = -0.05, table top is z = 0) or
  left the robot's workspace (its centre more than 0.95 m horizontally from the robot base at
  (-0.615, 0)); ends the episode.
* ``timeout``: ``max_episode_steps`` steps without either; ends the episode.

Time limits: the paper's 200 (peg) / 300 (charger) steps are the defaults (ManiSkill registers
100 / 200); the scripted expert needs ~50 steps, so the longer limit only gives corrected /
corrupted pilots room to recover. Pass ``max_episode_steps`` to change it.

Rewards: ``reward_mode="sparse"`` (default: 1.0 on the step the episode succeeds, else 0; all that
collection and evaluation need). For RL experts pass ``reward_mode="normalized_dense"`` (or
``"dense"``): the step reward is then ManiSkill's own shaped reward, passed through unchanged
(the peg's dense reward costs about half the step rate). PlugCharger-v1 ships no dense reward
(ManiSkill supports only "none" / "sparse" there), so for the charger `charger_dense_reward` below
provides one in the style of ManiSkill's staged rewards: reach the plug, grasp it, bring it to the
goal position (a coarse and a millimetre-scale term) and orientation while grasped, and the maximum
on success; "normalized_dense" divides it by that maximum (5), as ManiSkill does.

Success tolerance (charger only, for the PPO curriculum of the paper: 18 mm -> 5 mm):
``success_tolerance`` / `set_success_tolerance()` replaces the 5 mm position threshold of
PlugCharger's success test (the 0.2 rad angle threshold is kept) with the given distance in
metres; None restores ManiSkill's own test. The peg's success is geometric (head past the hole's
mid-depth) and has no tolerance to relax.

Backends:

* ``physx_cpu`` (default): ManiSkill refuses ``num_envs > 1`` on the CPU backend (RuntimeError:
  "Cannot set the sim backend to 'cpu' and have multiple environments"), so the batch is a list
  of single ManiSkill envs stepped in a loop (one process; parallelise across processes in the
  collector). Each env reset from seed ``s`` gives the same episode as ``gym.make(...).reset(seed=s)``,
  whatever ran before: the peg task rebuilds its scene with a new peg / hole size on every reset,
  and the charger is rebuilt too (``reconfigure_on_reset``), because a plain reset keeps PhysX's
  contact caches and a replayed seed then diverges. A rebuild costs ~20 ms: ManiSkill's own
  full ``gc.collect()`` inside it (~0.15 s with torch loaded, to release GPU memory) is skipped on
  the CPU backend, and the dead scenes are collected once every ``gc_every_rebuilds`` rebuilds
  instead (0: keep ManiSkill's collection in every rebuild).
* ``physx_cuda``: one ManiSkill env with ``num_envs`` parallel sub-scenes, batched torch ops only.
  Done envs keep being simulated (with a zero action) but report their frozen final observation.
  GPU caveats (ManiSkill behaviour): with ``num_envs > 1`` the peg geometry is sampled once at
  construction (``reconfiguration_freq=0``), and ManiSkill seeds its torch randomisation with the
  first seed of a reset call, so a seed fixes an episode only together with the reset pattern.
  Partial resets pass the full per-env seed list plus ``options={"env_idx": ...}``.

On a machine without a Vulkan render device, `ensure_render_fallback()` is applied before the
envs are built (see `csa_lightning.envs.headless`); ``render_backend="none"`` is used whenever
the fallback is active (and by default).

Construction, resets and steps run with `csa_lightning.envs.maniskill_speed`'s bit-identical
speed-ups (cheaper rotation algebra, arm controller, grasp test and pose reads inside ManiSkill,
inference mode): the same trajectories as ManiSkill as shipped, in less time per CPU episode
(`bench/maniskill_episode_cost.py`, README).
"""

from __future__ import annotations

import functools
import gc
from contextlib import contextmanager, nullcontext
from typing import Any, Callable, Iterator, TypeVar

import numpy as np
import torch

from csa_lightning.envs.base import BatchedEnvBase, EnvSpec
from csa_lightning.envs import maniskill_speed
from csa_lightning.envs.headless import ensure_render_fallback
from csa_lightning.envs.maniskill_privileged import (
    PRIV_GOAL,
    PRIV_GRASPED,
    PRIV_OBJ,
    PRIV_TCP,
    PRIVILEGED_DIM,
    ROBOT_BASE_XY,
    pack_privileged,
)

TASKS: dict[str, str] = {"peg": "PegInsertionSide-v1", "charger": "PlugCharger-v1"}
STATE_DIMS: dict[str, int] = {"peg": 43, "charger": 46}
JOINT_VELOCITY_DIMS: tuple[int, ...] = tuple(range(9, 18))  # qvel in both tasks' observation (layout above)
FINGER_DIMS: tuple[int, ...] = (7, 8)  # the Panda's two finger joints in qpos (layout above)
# The Panda gripper's pd_joint_pos targets for actions -1 / +1 (mani_skill/agents/robots/panda/panda.py:
# lower -0.01, "a trick to have force when the object is thin", upper 0.04)
GRIPPER_TARGET_RANGE: tuple[float, float] = (-0.01, 0.04)
DEFAULT_MAX_EPISODE_STEPS: dict[str, int] = {"peg": 200, "charger": 300}
CHARGER_SUCCESS_ANGLE = 0.2  # rad; PlugCharger-v1.evaluate(): dist <= 5e-3 and angle <= 0.2
REWARD_MODES = ("sparse", "dense", "normalized_dense")
ACTION_DIM = 7
OUTCOME_KEYS = ("success", "crash", "timeout")

CRASH_MIN_Z = -0.05
CRASH_MAX_XY_DIST = 0.95


def task_name(task: str) -> str:
    """Short name ("peg" / "charger") for a short name or a ManiSkill env id."""
    if task in TASKS:
        return task
    for short, env_id in TASKS.items():
        if task == env_id:
            return short
    raise ValueError(f"unknown ManiSkill task {task!r}; known: {sorted(TASKS)} / {sorted(TASKS.values())}")


def maniskill_spec(task: str, max_episode_steps: int | None = None, **_: Any) -> EnvSpec:
    """Static `EnvSpec` of a ManiSkill task (no env is built, mani_skill is not imported)."""
    short = task_name(task)
    steps = DEFAULT_MAX_EPISODE_STEPS[short] if max_episode_steps is None else int(max_episode_steps)
    return EnvSpec(
        name=short,
        state_dim=STATE_DIMS[short],
        goal_dim=0,
        action_dim=ACTION_DIM,
        action_low=(-1.0,) * ACTION_DIM,
        action_high=(1.0,) * ACTION_DIM,
        max_episode_steps=steps,
    )


def privileged_state(uenv: Any, task: str) -> torch.Tensor:
    """float32[n, 40] privileged state of a (batched) unwrapped ManiSkill env; the layout is
    `csa_lightning.envs.maniskill_privileged`.

    Everything is read on every call, the goal and hole poses too: the peg's box is kinematic, but
    its pose read back from PhysX changes in the last bits from step to step, and caching it
    changed the expert's trajectories."""
    agent = uenv.agent
    tcp = agent.tcp.pose.raw_pose
    qpos = agent.robot.get_qpos()
    n, dev = tcp.shape[0], tcp.device
    if task_name(task) == "peg":
        obj = uenv.peg
        hole = uenv.box_hole_pose.raw_pose
        size = uenv.peg_half_sizes.to(dev).reshape(n, 3)
        clearance = uenv.box_hole_radii.to(dev).reshape(n, 1)
    else:
        obj = uenv.charger
        hole = uenv.receptacle.pose.raw_pose
        size = torch.as_tensor(uenv._base_size, dtype=torch.float32, device=dev).expand(n, 3)
        clearance = torch.full((n, 1), float(uenv._clearance), device=dev)
    fields = {
        "tcp_pose": tcp,
        "gripper_opening": qpos[:, -2] + qpos[:, -1],
        "object_pose": obj.pose.raw_pose,
        "object_goal_pose": uenv.goal_pose.raw_pose.expand(n, 7),
        "hole_pose": hole.expand(n, 7),
        "object_half_size": size,
        "clearance": clearance,
        "is_grasped": agent.is_grasping(obj),
        "tcp_linear_velocity": agent.tcp.linear_velocity,
        "tcp_angular_velocity": agent.tcp.angular_velocity,
    }
    return pack_privileged(fields, n)

CHARGER_DENSE_MAX = 5.0


def charger_dense_reward(privileged: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
    """float32[n] staged charger reward in [0, 5] from the privileged state (see the docstring)."""
    tcp_p, obj, goal = privileged[:, PRIV_TCP][:, :3], privileged[:, PRIV_OBJ], privileged[:, PRIV_GOAL]
    grasped = privileged[:, PRIV_GRASPED]
    reach = 1.0 - torch.tanh(10.0 * torch.linalg.norm(tcp_p - obj[:, :3], dim=1))
    dist = torch.linalg.norm(goal[:, :3] - obj[:, :3], dim=1)
    # angle between unit quaternions (w, x, y, z): 2 acos |<q1, q2>|
    dot = (goal[:, 3:7] * obj[:, 3:7]).sum(dim=1).abs().clamp(max=1.0)
    angle = 2.0 * torch.acos(dot)
    place = (1.0 - torch.tanh(10.0 * dist)) + (1.0 - torch.tanh(100.0 * dist)) + (1.0 - torch.tanh(2.0 * angle))
    reward = reach + grasped + grasped * place * (2.0 / 3.0)  # <= 4 before success
    return torch.where(success.reshape(-1), torch.full_like(reward, CHARGER_DENSE_MAX), reward).float()


@functools.lru_cache(maxsize=None)
def _robot_base_xy(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    with torch.inference_mode(False):  # usable inside and outside the env's inference mode
        return torch.tensor(ROBOT_BASE_XY, dtype=dtype, device=device)


def crashed(privileged: torch.Tensor) -> torch.Tensor:
    """bool[n]: object below the table top by more than 5 cm, or outside the robot's workspace."""
    obj = privileged[:, PRIV_OBJ]
    base = _robot_base_xy(obj.dtype, obj.device)
    far = torch.linalg.norm(obj[:, :2] - base, dim=1) > CRASH_MAX_XY_DIST
    return (obj[:, 2] < CRASH_MIN_Z) | far


def _to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


_Method = TypeVar("_Method", bound=Callable[..., Any])


def _in_step_context(method: _Method) -> _Method:
    """Run a method's ManiSkill calls under `maniskill_speed.step_context()` (inference mode)."""

    @functools.wraps(method)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        with maniskill_speed.step_context():
            return method(self, *args, **kwargs)

    return wrapper  # type: ignore[return-value]


class _NoCollect:
    """Stands in for the `gc` module inside ManiSkill's scene teardown (`BaseEnv._clear`)."""

    @staticmethod
    def collect(generation: int = 2) -> int:  # noqa: ARG004
        return 0


@contextmanager
def _skip_maniskill_gc() -> Iterator[None]:
    """Run a ManiSkill reset without the full `gc.collect()` its `_clear()` makes on every rebuild.

    That collection exists to release GPU memory; on the CPU backend, with torch imported, it is
    ~0.15 s of a ~0.17 s rebuild. The old scene (a reference cycle) then waits for the caller's
    next collection. ManiSkill versions that no longer call ``gc`` there are left alone."""
    import mani_skill.envs.sapien_env as sapien_env

    if getattr(sapien_env, "gc", None) is not gc:
        yield
        return
    sapien_env.gc = _NoCollect
    try:
        yield
    finally:
        sapien_env.gc = gc


class ManiSkillBatchedEnv(BatchedEnvBase):
    """`BatchedEnv` over a ManiSkill 3 task; see the module docstring for obs, outcome, backends.

    `info` holds the bool arrays ``success``, ``crash``, ``timeout`` (sticky once done) and the
    int array ``elapsed_steps``. `step()` also returns ``obs["privileged"]`` for the experts.
    """

    outcome_keys = OUTCOME_KEYS  # success before crash

    def __init__(
        self,
        task: str,
        num_envs: int,
        sim_backend: str = "physx_cpu",
        max_episode_steps: int | None = None,
        control_mode: str = "pd_ee_delta_pose",
        device: str | None = None,
        reward_mode: str = "sparse",
        render_backend: str | None = None,
        success_tolerance: float | None = None,
        reconfigure_on_reset: bool | None = None,
        gc_every_rebuilds: int = 64,
        **make_kwargs: Any,
    ):
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {reward_mode!r}")
        if gc_every_rebuilds < 0:
            raise ValueError(f"gc_every_rebuilds must be >= 0, got {gc_every_rebuilds}")
        self.reward_mode = reward_mode
        self.task = task_name(task)
        self.success_tolerance: float | None = None
        self.set_success_tolerance(success_tolerance)
        self.env_id = TASKS[self.task]
        super().__init__(num_envs, maniskill_spec(self.task, max_episode_steps), {"privileged": PRIVILEGED_DIM})
        self.max_episode_steps = self.spec.max_episode_steps
        self.sim_backend = sim_backend
        self.headless = ensure_render_fallback()
        if render_backend is None or self.headless:
            render_backend = "none"
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the ManiSkill envs)

        self._gpu = sim_backend not in ("physx_cpu", "cpu")
        # A plain CPU reset keeps PhysX's contact / warm-start caches from the previous episode, so
        # replaying a seed with the same actions diverged (0.43 max obs difference after 80 charger
        # steps); rebuilding the scene makes a seed fix the episode. The peg task already rebuilds
        # its scene on every reset (new peg / hole sizes).
        if reconfigure_on_reset is None:
            reconfigure_on_reset = not self._gpu and self.task == "charger"
        self._reset_options = {"reconfigure": True} if reconfigure_on_reset else None
        self.gc_every_rebuilds = int(gc_every_rebuilds)
        self._rebuilds_since_gc = 0
        kwargs = dict(
            obs_mode="state",
            control_mode=control_mode,
            # the charger's dense reward is ours (charger_dense_reward); ManiSkill computes its sparse one
            reward_mode="sparse" if self.task == "charger" else reward_mode,
            render_backend=render_backend,
            sim_backend=sim_backend,
            # we enforce the time limit ourselves (ManiSkill's TimeLimit would truncate silently)
            max_episode_steps=self.max_episode_steps + 1,
            **make_kwargs,
        )
        maniskill_speed.enable()
        with maniskill_speed.step_context():
            if self._gpu:
                if device is not None and ":" not in sim_backend and ":" in str(device):
                    # e.g. device="cuda:1" -> sim_backend="physx_cuda:1"
                    kwargs["sim_backend"] = f"{sim_backend}:{str(device).split(':', 1)[1]}"
                env = gym.make(self.env_id, num_envs=self.num_envs, **kwargs)
                self.envs = [env]
                self.device = env.unwrapped.device
            else:
                self.envs = [gym.make(self.env_id, **kwargs) for _ in range(self.num_envs)]
                self.device = torch.device("cpu")
        self._uenvs = [e.unwrapped for e in self.envs]
        self._seeds = np.zeros(self.num_envs, dtype=np.int64)

    # ------------------------------------------------------------------ helpers
    @property
    def unwrapped_envs(self) -> list[Any]:
        """The unwrapped ManiSkill env(s): one per env on CPU, a single batched one on GPU.

        Step them inside `maniskill_speed.step_context()`, as this class does: their tensors are
        made under inference mode."""
        return list(self._uenvs)

    def set_success_tolerance(self, tolerance: float | None) -> None:
        """Charger only: success when the plug is within `tolerance` metres (None: ManiSkill's 5 mm)."""
        if tolerance is not None:
            if self.task != "charger":
                raise ValueError(
                    f"success_tolerance is only defined for the charger task (got task {self.task!r}); "
                    "the peg's success is geometric"
                )
            tolerance = float(tolerance)
            if not tolerance > 0:
                raise ValueError(f"success_tolerance must be > 0 metres, got {tolerance}")
        self.success_tolerance = tolerance

    def _success(self, info: dict[str, Any]) -> np.ndarray:
        if self.success_tolerance is None:
            return _to_numpy(info["success"]).reshape(-1).astype(bool)
        dist = _to_numpy(info["obj_to_goal_dist"]).reshape(-1)
        angle = _to_numpy(info["obj_to_goal_angle"]).reshape(-1)
        return (dist <= self.success_tolerance) & (angle <= CHARGER_SUCCESS_ANGLE)

    def _dense_reward(self, env_reward: Any, priv: torch.Tensor, success: np.ndarray) -> np.ndarray:
        if self.task != "charger":
            return _to_numpy(env_reward).reshape(-1).astype(np.float32)  # ManiSkill's own
        r = charger_dense_reward(priv.cpu(), torch.as_tensor(np.asarray(success, dtype=bool)))
        if self.reward_mode == "normalized_dense":
            r = r / CHARGER_DENSE_MAX
        return r.numpy().astype(np.float32)

    def _privileged(self, k: int) -> torch.Tensor:
        return privileged_state(self._uenvs[k], self.task)

    def _collect_dead_scenes(self, rebuilds: int) -> None:
        """A full collection once every `gc_every_rebuilds` rebuilds (ManiSkill's was skipped)."""
        self._rebuilds_since_gc += rebuilds
        if self._rebuilds_since_gc >= self.gc_every_rebuilds:
            gc.collect()
            self._rebuilds_since_gc = 0

    # ------------------------------------------------------------------ BatchedEnvBase
    @_in_step_context
    def _reset_envs(self, env_ids: list[int], seeds: list[int]) -> None:
        self._seeds[env_ids] = seeds
        if self._gpu:
            uenv = self._uenvs[0]
            options: dict[str, Any] = {}
            if len(env_ids) != self.num_envs:
                options["env_idx"] = torch.as_tensor(env_ids, dtype=torch.long, device=self.device)
            obs, _ = uenv.reset(seed=self._seeds.tolist(), options=options)
            priv = _to_numpy(self._privileged(0))
            self._set_obs(env_ids, observation=_to_numpy(obs)[env_ids], privileged=priv[env_ids])
            return
        rebuilds = 0
        with _skip_maniskill_gc() if self.gc_every_rebuilds else nullcontext():
            for i, seed in zip(env_ids, seeds):
                uenv = self._uenvs[i]
                obs, info = uenv.reset(seed=seed, options=self._reset_options)
                rebuilds += bool(info.get("reconfigure", False))
                priv = _to_numpy(self._privileged(i)).reshape(-1)
                self._set_obs(i, observation=_to_numpy(obs).reshape(-1), privileged=priv)
        if self.gc_every_rebuilds:
            self._collect_dead_scenes(rebuilds)

    @_in_step_context
    def _step_envs(self, actions: np.ndarray, active: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        actions = np.clip(np.nan_to_num(actions), -1.0, 1.0)
        if self._gpu:
            uenv = self._uenvs[0]
            act = torch.as_tensor(actions, device=self.device)
            act[torch.as_tensor(self._done, device=self.device)] = 0.0
            obs, env_reward, _, _, info = uenv.step(act)
            priv_t = self._privileged(0)
            success = self._success(info)
            reward = np.zeros(self.num_envs, dtype=np.float32)
            if self.reward_mode != "sparse":
                reward = self._dense_reward(env_reward, priv_t, success)
            crash = _to_numpy(crashed(priv_t)).reshape(-1)
            self._set_obs(active, observation=_to_numpy(obs)[active], privileged=_to_numpy(priv_t)[active])
            success, crash, reward = success[active], crash[active], reward[active]
        else:
            success = np.zeros(active.size, dtype=bool)
            crash = np.zeros(active.size, dtype=bool)
            reward = np.zeros(active.size, dtype=np.float32)
            for j, i in enumerate(active):
                obs, env_reward, _, _, info = self._uenvs[i].step(actions[i : i + 1])
                priv_t = self._privileged(i)
                self._set_obs(i, observation=_to_numpy(obs).reshape(-1), privileged=_to_numpy(priv_t).reshape(-1))
                success[j] = bool(self._success(info)[0])
                if self.reward_mode != "sparse":
                    reward[j] = float(self._dense_reward(env_reward, priv_t, success[j : j + 1])[0])
                crash[j] = bool(crashed(priv_t)[0])
        if self.reward_mode == "sparse":
            reward = success.astype(np.float32)
        return reward, {"success": success, "crash": crash}

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []
        self._uenvs = []
