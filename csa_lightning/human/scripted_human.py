"""A scripted stand-in for a person at the keyboard, recording play sessions without a window.

    python -m csa_lightning.human.scripted_human --out runs/lander/play/scripted [--episodes 10]
        [--student CKPT [--dagger] --alpha 0.3 --alpha_schedule 0:0.3,400:0.5]

The "human" is the heuristic expert (``make_expert("heuristic", "lander")``, which sees the pad as
a person does) with two human limits: a reaction delay (it acts on what it saw `reaction_steps`
frames ago) and keyboard quantisation (each action dimension is a key: -1, 0 or +1). With the
defaults (0.2 s, threshold 0.5) it lands about a third of the time, like the paper's surrogates.
Sessions go through the same `Cockpit` and recorder as `play`, so they are real sessions: `replay`
renders them and the recorded pilot (`csa_lightning.pilots.recorded`) learns from them. Time is
simulated (frame / fps): a scripted session is reproducible to the bit.
"""

from __future__ import annotations

import argparse
from collections import deque
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from tensordict.nn import TensorDictModule

from csa_lightning.atomic import ensure_writable
from csa_lightning.copilots.base import Copilot
from csa_lightning.envs.lander import GoalLunarLander, lander_spec
from csa_lightning.experts import make_expert
from csa_lightning.human.cockpit import Cockpit, session_copilot, starting_alpha
from csa_lightning.human.session import SessionRecorder
from csa_lightning.human.settings import PlaySettings, ScriptedHumanSettings
from csa_lightning.pilots import DEFAULT_ALPHAS, Pilot
from csa_lightning.seeds import derived_seed

DEFAULT_EPISODES = 10  # ~3K steps, ~0.5 MB: enough for a recorded pilot in tests and demos
DEFAULT_ALPHA = float(np.median(DEFAULT_ALPHAS["lander"]))  # with --student: the median of the lander's default grid (0.3)


class ScriptedHuman(Pilot):
    """The expert, late by `reaction_steps` and quantised to keys (batched, like every pilot)."""

    name = "scripted_human"

    def __init__(self, expert: TensorDictModule, settings: ScriptedHumanSettings, action_low: Sequence[float], action_high: Sequence[float]) -> None:
        super().__init__(expert, 0.0, action_low, action_high)
        self.settings = settings
        self.seen: deque[dict[str, np.ndarray]] = deque(maxlen=settings.reaction_steps + 1)

    def reset(self, num_envs: int, seed: int) -> None:
        super().reset(num_envs, seed)
        self.seen.clear()

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        self.seen.append({k: np.array(v, copy=True) for k, v in obs.items()})
        late = self.seen[0]  # what it saw reaction_steps frames ago (the first frame until then)
        action = quantise(self.expert_action(late), self.settings.key_threshold)
        self.previous = action
        return action


def quantise(action: np.ndarray, threshold: float) -> np.ndarray:
    """Each dimension to a key state: +1 above `threshold`, -1 below -threshold, else 0."""
    return np.where(action > threshold, 1.0, np.where(action < -threshold, -1.0, 0.0)).astype(np.float32)


def parse_schedule(text: str | None) -> dict[int, float]:
    """'0:0.3,400:0.5' -> {0: 0.3, 400: 0.5}: alpha from that recorded row on."""
    if not text:
        return {}
    try:
        pairs = [item.split(":") for item in text.split(",") if item]
        return {int(row): float(alpha) for row, alpha in pairs}
    except ValueError:
        raise SystemExit(f"--alpha_schedule must look like 0:0.3,400:0.5 (row:alpha,...), got {text!r}") from None


def record_scripted_session(out: str | Path, episodes: int = DEFAULT_EPISODES, human: ScriptedHumanSettings | None = None,
                            copilot: Copilot | None = None, alpha: float = 0.0, schedule: Mapping[int, float] | None = None,
                            pipeline_seed: int = 0, first_episode: int = 0, env_kwargs: Mapping[str, Any] | None = None,
                            fps: int = PlaySettings.fps, metadata: Mapping[str, Any] | None = None) -> Path:
    """Fly `episodes` episodes of the "play" seed stream with the scripted human; write the session to `out`."""
    human = human or ScriptedHumanSettings()
    env_kwargs = dict(env_kwargs or {})
    env = GoalLunarLander(**env_kwargs)
    spec = lander_spec(env.max_episode_steps)
    recorder = SessionRecorder({"state": spec.state_dim, "goal": spec.goal_dim, "action": spec.action_dim}, {
        "env": "lander", "env_kwargs": env_kwargs, "env_spec": spec.to_dict(), "fps": int(fps), "clock": "simulated (frame / fps)",
        "pilot": {"kind": "scripted_human", "expert": "heuristic", **human.to_dict()}, "pipeline_seed": int(pipeline_seed),
        **dict(metadata or {})})
    cockpit = Cockpit(env, copilot, alpha, PlaySettings.alpha_step, pipeline_seed, recorder, copilot_on=copilot is not None,
                      first_episode=first_episode)
    pilot = ScriptedHuman(make_expert("heuristic", "lander"), human, spec.action_low, spec.action_high)
    schedule, row = dict(schedule or {}), 0
    try:
        for e in range(int(episodes)):
            cockpit.start_episode(row / fps)
            pilot.reset(1, derived_seed("scripted_human", pipeline_seed, cockpit.next_k - 1))  # its generator is unused
            while cockpit.in_episode:
                if row in schedule:
                    cockpit.set_alpha(schedule[row], row / fps, "schedule")
                action = pilot.act({k: v[None] for k, v in cockpit.obs.items()})[0]
                cockpit.step(action, frame=row, frame_ms=1000.0 / fps, t=row / fps)
                row += 1
    finally:
        env.close()
    return recorder.write(out, cockpit.metadata())


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m csa_lightning.human.scripted_human", description=__doc__.split("\n\n")[0])
    d = ScriptedHumanSettings()
    p.add_argument("--out", required=True, help="the session folder to write (replaced atomically)")
    p.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help=f"episodes to fly (default {DEFAULT_EPISODES})")
    p.add_argument("--reaction_steps", type=int, default=d.reaction_steps, help=f"reaction delay in frames (default {d.reaction_steps} = 0.2 s)")
    p.add_argument("--key_threshold", type=float, default=d.key_threshold, help=f"expert action above which a key is pressed (default {d.key_threshold})")
    p.add_argument("--student", default=None, help="a student checkpoint to fly with (default: no copilot)")
    p.add_argument("--dagger", action="store_true", help="CSA-dagger (the student's forward model gives the intent)")
    p.add_argument("--adaptive", action="store_true", help="with --student: the adaptive copilot (alpha per step, --alpha its cap)")
    p.add_argument("--adaptive_rule", default=None, metavar="NAME=V,...", help="with --adaptive: overrides of its rule's constants")
    p.add_argument("--alpha", type=float, default=None, help=f"assistance with --student (default {DEFAULT_ALPHA}, the lander grid's median; "
                                                              "with --adaptive 1.0, the rule alone)")
    p.add_argument("--alpha_schedule", default=None, help="alpha changes by recorded row, e.g. 0:0.3,400:0.5")
    p.add_argument("--seed", type=int, default=0, help="pipeline seed of the 'play' episode stream (default 0)")
    p.add_argument("--first_episode", type=int, default=0, help="first episode k of that stream (default 0)")
    p.add_argument("--max_episode_steps", type=int, default=None, help="episode step limit (default: the env's 1000)")
    return p


def main(args: Sequence[str] | None = None) -> Path:
    ns = _parser().parse_args(args)
    try:
        human = ScriptedHumanSettings(ns.reaction_steps, ns.key_threshold)
    except ValueError as err:
        raise SystemExit(f"scripted_human: {err}") from None
    copilot, record = None, None
    if (ns.adaptive or ns.adaptive_rule) and not ns.student:
        raise SystemExit("scripted_human: --adaptive / --adaptive_rule need --student <checkpoint>")
    if ns.student:
        from csa_lightning.copilots.adaptive_rule import AdaptiveRule

        try:
            copilot, record = session_copilot(ns.student, ns.dagger, ns.adaptive, AdaptiveRule.parse_overrides(ns.adaptive_rule))
        except (FileNotFoundError, ValueError) as err:
            raise SystemExit(f"--student: {err}") from None
    ensure_writable(Path(ns.out).absolute().parent, "session folder")
    env_kwargs = {"max_episode_steps": ns.max_episode_steps} if ns.max_episode_steps else {}
    meta = {"copilot": record}
    alpha = starting_alpha(ns.alpha, ns.adaptive, DEFAULT_ALPHA)
    path = record_scripted_session(ns.out, ns.episodes, human, copilot, alpha if copilot else 0.0, parse_schedule(ns.alpha_schedule),
                                   ns.seed, ns.first_episode, env_kwargs, metadata=meta)
    print(f"scripted session -> {path}")
    return path


if __name__ == "__main__":
    main()
