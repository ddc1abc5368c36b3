"""A user's own gymnasium task through the whole chain without editing the package (issue 15):
registered from this file, collected, trained (teacher, forward model, student), rolled out; the
copilot clips to the env's action bounds, not to the range the expert's data happened to span;
the gymnasium-task contract's breaches are clear errors."""

from __future__ import annotations

import gymnasium as gym
import lightning as L
import numpy as np
import pytest
import torch
from gymnasium import spaces

from csa_lightning import CSACopilot
from csa_lightning.callbacks import RolloutCallback
from csa_lightning.datamodules import TransitionDataModule, collect, read_metadata
from csa_lightning.envs import env_spec, make_batched_env, register_gym_env
from csa_lightning.evaluation.rollout import rollout
from csa_lightning.experts import make_expert
from csa_lightning.modules import ConsistencyStudent, EDMTeacher, ForwardModel
from csa_lightning.nets import compute_stats
from csa_lightning.pilots import make_pilot
from csa_lightning.tasks import Task, register
from helpers import quick_trainer

LOW, HIGH = -2.0, 2.0  # the env's action bounds
EXPERT_MAX = 0.5  # the expert never pushes harder: the data's action range is [-0.5, 0.5]


class Slide(gym.Env):
    """A 1-D mass that must stop on a goal at -0.5 or +0.5 (drawn by the seed); crash at |x| >= 1."""

    def __init__(self, max_episode_steps: int = 40) -> None:
        self.observation_space = spaces.Dict(
            {"observation": spaces.Box(-np.inf, np.inf, (2,), np.float32), "goal": spaces.Box(-1, 1, (1,), np.float32)}
        )
        self.action_space = spaces.Box(LOW, HIGH, (1,), np.float32)
        self.max_episode_steps = max_episode_steps
        self.state = np.zeros(2, np.float32)
        self.goal = np.zeros(1, np.float32)

    def _obs(self):
        return {"observation": self.state.copy(), "goal": self.goal.copy()}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.goal = np.array([self.np_random.choice([-0.5, 0.5])], np.float32)
        self.state = np.array([self.np_random.uniform(-0.1, 0.1), 0.0], np.float32)
        return self._obs(), {}

    def step(self, action):
        x, v = self.state
        v = v + 0.2 * (float(np.clip(action[0], LOW, HIGH)) - v)
        x = x + 0.2 * v
        self.state = np.array([x, v], np.float32)
        crash = abs(x) >= 1.0
        success = not crash and abs(x - self.goal[0]) < 0.05 and abs(v) < 0.1
        return self._obs(), float(success) - float(crash), success or crash, False, {"success": success, "crash": crash}


class SlideExpert(torch.nn.Module):
    def forward(self, observation, goal):
        x, v = observation[..., :1], observation[..., 1:2]
        return (2.0 * (goal - x) - 1.0 * v).clamp(-EXPERT_MAX, EXPERT_MAX)


def _trainer(steps: int, **kwargs) -> L.Trainer:
    options = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    return L.Trainer(max_steps=steps, **{**options, **kwargs})


TASK = register("test_slide", Slide, SlideExpert, eps={"noisy": 0.5}, alphas=(0.2, 0.5))


@pytest.fixture(scope="module", autouse=True)
def trust_this_module():
    """The references below name this module's task: the user's opt-in (csa_lightning/trust.py)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("CSA_TRUSTED_IMPORTS", __name__)
        yield


# ------------------------------------------------------------------------------ the chain
@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """collect -> teacher (self-fit, bounds from the datamodule) -> forward model (plain loader,
    bounds from its init args) -> student (with the rollout callback) at toy size."""
    root = tmp_path_factory.mktemp("own_task")
    data = collect(str(root / "data"), env=TASK.env, expert=TASK.expert, num_transitions=1500, num_envs=4, progress=False)
    dm = TransitionDataModule(str(data), env=TASK.env, batch_size=256)
    paths = {k: str(root / f"{k}.ckpt") for k in ("teacher", "forward", "student")}
    teacher = EDMTeacher(dm.state_dim, dm.action_dim, hidden_dim=64)
    trainer = quick_trainer(80)
    trainer.fit(teacher, dm)
    trainer.save_checkpoint(paths["teacher"])
    forward = ForwardModel(dm.state_dim, dm.action_dim, hidden_dim=32, action_low=[LOW], action_high=[HIGH])
    trainer = quick_trainer(30)
    trainer.fit(forward, train_dataloaders=dm.train_dataloader())
    trainer.save_checkpoint(paths["forward"])
    student = ConsistencyStudent(paths["teacher"], paths["forward"])
    trainer = _trainer(40, callbacks=[RolloutCallback(episodes=4, seed=0)], check_val_every_n_epoch=4)
    trainer.fit(student, dm)
    trainer.save_checkpoint(paths["student"])
    return dict(paths, data=data, dm=dm, teacher=teacher, forward=forward, metrics=dict(trainer.callback_metrics))


def test_the_dataset_records_the_users_task(chain):
    meta = read_metadata(chain["data"])
    assert meta["env"] == "test_slide" and meta["expert"] == "scripted" and meta["expert_success_rate"] > 0.5
    assert meta["action_low"] == [LOW] and meta["action_high"] == [HIGH]
    actions = chain["dm"].data["action"]
    assert actions.abs().max() <= EXPERT_MAX + 1e-6  # the data spans far less than the env allows


def test_self_fitted_normalisers_take_the_envs_bounds_not_the_datas(chain):
    for module in (chain["teacher"], chain["forward"]):
        n = module.normalizer
        assert bool(n.fitted)
        assert n.action_low.tolist() == [LOW] and n.action_high.tolist() == [HIGH]
        assert n.action_max.item() <= EXPERT_MAX + 1e-6  # the scaling still uses the data's range


def test_the_copilot_respects_the_envs_bounds_not_the_datas(chain):
    for dagger in (False, True):
        copilot = CSACopilot.from_checkpoint(chain["student"], dagger=dagger)
        state = torch.tensor([[0.0, 0.0], [0.2, 0.1], [-0.3, 0.0]])
        user = torch.tensor([[1.5], [5.0], [-5.0]])
        out = copilot.act(state, user, 0.02)  # a small alpha barely changes the user's action
        assert out[0, 0] > 1.0, "clipped to the data's range [-0.5, 0.5] instead of the env's [-2, 2]"
        assert out[1, 0] <= HIGH and out[2, 0] >= LOW
        out = copilot.act(state, user, 1.0)
        assert torch.all(out >= LOW) and torch.all(out <= HIGH)


def test_rollouts_on_the_users_task(chain):
    assert "charts/rollout_success" in chain["metrics"]  # the callback rolled the registered pilots
    env = TASK.make_env(6)
    expert = TASK.make_expert()
    pilot = make_pilot("noisy", expert, TASK.eps["noisy"], env.spec.action_low, env.spec.action_high)
    copilot = CSACopilot.from_checkpoint(chain["student"])
    result = rollout(env, pilot, copilot, 0.5, list(range(6)), pilot_seed=0)
    assert result.success.shape == (6,) and result.copilot_calls > 0
    assert np.all(result.success | result.crash | result.timeout | (result.episode_length < env.spec.max_episode_steps))


def test_the_task_record_and_spec():
    assert TASK == Task(env="test_slide", expert="scripted")
    assert TASK.eps == {"noisy": 0.5} and TASK.alphas == (0.2, 0.5)
    spec = TASK.spec
    assert (spec.state_dim, spec.goal_dim, spec.action_dim, spec.max_episode_steps) == (2, 1, 1, 40)
    assert spec.action_low == (LOW,) and spec.action_high == (HIGH,)
    assert env_spec("test_slide", max_episode_steps=7).max_episode_steps == 7  # env kwargs reach the factory
    assert TASK.make_env(2) is not None and make_batched_env("test_slide", 2, max_episode_steps=7).spec.max_episode_steps == 7


# ------------------------------------------------------------------------------ references
def test_module_attribute_references_need_no_registration():
    name = f"{__name__}:Slide"
    env = make_batched_env(name, 3)
    obs = env.reset([1, 2, 3])
    assert obs["observation"].shape == (3, 2) and obs["goal"].shape == (3, 1)
    expert = make_expert(f"{__name__}:SlideExpert", name)
    action = expert(observation=torch.as_tensor(obs["observation"]), goal=torch.as_tensor(obs["goal"]))
    _, _, _, info = env.step(action.detach().numpy())
    assert set(info) >= {"success", "crash", "ended", "timeout", "elapsed_steps"}


def test_bad_references_say_what_to_fix():
    with pytest.raises(ModuleNotFoundError, match="PYTHONPATH"):
        env_spec("no_such_package.envs:make_env")
    with pytest.raises(AttributeError, match="has no attribute 'Nope'"):
        env_spec(f"{__name__}:Nope")
    with pytest.raises(ValueError, match="exactly one ':'"):
        env_spec("a:b:c")
    with pytest.raises(ValueError, match="package.module:factory"):
        env_spec("not_registered")
    with pytest.raises(TypeError, match="takes no expert_kwargs"):
        make_expert(f"{__name__}:a_policy", "test_slide", gain=2.0)


def a_policy(observation, goal):
    return np.zeros((observation.shape[0], 3), np.float32)  # wrong action size for Slide


def test_an_expert_of_the_wrong_action_size_is_named():
    expert = make_expert(f"{__name__}:a_policy", "test_slide")
    with pytest.raises(ValueError, match=r"expert .*a_policy.* expected \(2, 1\)"):
        expert(observation=torch.zeros(2, 2), goal=torch.zeros(2, 1))


# ------------------------------------------------------------------------------ the contract
class Configurable(gym.Env):
    """An env whose spaces and info are set per test, to break one rule at a time."""

    def __init__(self, action_space=None, observation_space=None, info=None, obs=None, max_episode_steps=5):
        self.action_space = action_space or spaces.Box(-1, 1, (1,), np.float32)
        self.observation_space = observation_space or spaces.Box(-1, 1, (3,), np.float32)
        self.info, self.obs = info, obs
        if max_episode_steps is not None:
            self.max_episode_steps = max_episode_steps

    def _obs(self):
        return self.obs if self.obs is not None else np.zeros(3, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        info = {"success": False, "crash": False} if self.info is None else self.info
        return self._obs(), 0.0, False, False, info


def _register(name, **kwargs):
    register_gym_env(name, lambda **kw: Configurable(**{**kwargs, **kw}))
    return name


def test_a_box_observation_means_no_goal_and_timeouts_are_reported():
    env = make_batched_env(_register("box_obs"), 2)
    obs = env.reset([0, 1])
    assert obs["observation"].shape == (2, 3) and obs["goal"].shape == (2, 0)
    for _ in range(5):
        _, _, done, info = env.step(np.zeros((2, 1), np.float32))
    assert done.all() and info["timeout"].all() and not info["success"].any()


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(action_space=spaces.Discrete(4)), TypeError, "action_space must be a 1-D gymnasium.spaces.Box"),
        (dict(action_space=spaces.Box(-np.inf, np.inf, (2,), np.float32)), ValueError, "infinite bounds"),
        (dict(observation_space=spaces.Box(-1, 1, (2, 2), np.float32)), TypeError, "FlattenObservation"),
        (dict(observation_space=spaces.Dict({"observation": spaces.Box(-1, 1, (3,)), "pad": spaces.Box(-1, 1, (1,))})),
         TypeError, r"move \['pad'\] into 'observation'"),
        (dict(max_episode_steps=None), ValueError, "no episode limit"),
    ],
)
def test_spaces_that_break_the_contract_are_clear_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        env_spec(_register(f"bad_{match[:12]}", **kwargs))


def test_a_missing_info_key_is_named_after_the_first_step():
    env = make_batched_env(_register("no_crash_key", info={"success": False}), 2)
    env.reset([0, 1])
    with pytest.raises(KeyError, match=r"info has no \['crash'\].*on every step"):
        env.step(np.zeros((2, 1), np.float32))


def test_a_goal_key_without_a_goal_space_is_named():
    dict_space = spaces.Dict({"observation": spaces.Box(-1, 1, (3,), np.float32)})
    obs = {"observation": np.zeros(3, np.float32), "goal": np.zeros(1, np.float32)}
    env = make_batched_env(_register("undeclared_goal", observation_space=dict_space, obs=obs), 1)
    with pytest.raises(TypeError, match="'goal' key but its observation_space has no 'goal' space"):
        env.reset([0])


def test_a_factory_that_is_not_a_gymnasium_env_is_named():
    register_gym_env("not_an_env", lambda **_: object())
    with pytest.raises(TypeError, match="expected a gymnasium.Env"):
        env_spec("not_an_env")


# ------------------------------------------------------------------------------ bounds, hparams
def test_compute_stats_never_takes_the_bounds_from_the_data():
    obs, act = torch.randn(50, 3), 0.3 * torch.rand(50, 2)
    with pytest.warns(UserWarning, match="will not clip"):
        stats = compute_stats(obs, act, obs + 0.1)
    assert stats["action_low"] == [float("-inf")] * 2 and stats["action_high"] == [float("inf")] * 2
    stats = compute_stats(obs, act, obs + 0.1, action_low=[-1, -1], action_high=[1, 1])
    assert stats["action_low"] == [-1.0, -1.0] and stats["action_max"] == pytest.approx(act.amax(0).tolist())
    with pytest.raises(ValueError, match="need 2 values"):
        compute_stats(obs, act, obs + 0.1, action_low=[-1], action_high=[1])
    with pytest.raises(ValueError, match="give both"):
        EDMTeacher(3, 2, action_low=[-1, -1])


def test_hyperparameters_reach_tensorboard(chain, tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = TensorBoardLogger(str(tmp_path), name="teacher", version="", default_hp_metric=False)
    teacher = EDMTeacher(2, 1, hidden_dim=16, lr=1e-3)
    trainer = _trainer(3, logger=logger)
    trainer.fit(teacher, chain["dm"])
    logger.experiment.flush()
    events = EventAccumulator(logger.log_dir)
    events.Reload()
    assert "_hparams_/experiment" in events.PluginTagToContent("hparams")
    text = events.Tensors("hparams/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "| lr | 0.001 |" in text and "| data/batch_size | 256 |" in text and "normalizer_stats" not in text
