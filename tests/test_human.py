"""Human in the loop on the lander: `play` headless with scripted keys, the session format, `replay`,
the recorded pilot (fitted from sessions) in the evaluation protocol, and training-time videos."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
pytest.importorskip("pygame")

from csa_lightning import seeds  # noqa: E402
from csa_lightning.human.session import OUTCOMES, SessionError, load_session  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "conf" / "lander.yaml")
FRAMES = 320
# frame -> what happens. Episode 0 is a free fall with the copilot off (a crash near frame 89);
# the 1.5 s banner follows, episode 1 starts near frame 165 and the copilot comes on at frame 200.
KEYS = [
    {"frame": 0, "type": "press", "key": "c"},  # copilot off
    {"frame": 10, "type": "press", "key": "="},  # alpha 0.30 -> 0.35
    {"frame": 20, "type": "press", "key": "-"},  # 0.30
    {"frame": 30, "type": "press", "key": "-"},  # 0.25
    {"frame": 200, "type": "press", "key": "c"},  # copilot on
    {"frame": 210, "type": "down", "key": "up"},  # main engine held for 30 frames
    {"frame": 240, "type": "up", "key": "up"},
    {"frame": 250, "type": "press", "key": "="},  # 0.30
]


def save_random(module, path: Path) -> str:
    torch.save({"state_dict": module.state_dict(), "csa": module.csa_metadata()}, path)
    return str(path)


@pytest.fixture(scope="module")
def student(tmp_path_factory) -> str:
    """A random-weight student with a forward model (CSA and CSA-dagger), saved like a trained one."""
    from csa_lightning.modules import ConsistencyStudent, EDMTeacher, ForwardModel

    folder = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    teacher = save_random(EDMTeacher(8, 2, hidden_dim=32, num_layers=2), folder / "teacher.ckpt")
    forward = save_random(ForwardModel(8, 2, hidden_dim=32), folder / "forward.ckpt")
    return save_random(ConsistencyStudent(teacher, forward), folder / "student.ckpt")


@pytest.fixture(scope="module")
def scripted(tmp_path_factory) -> Path:
    """Three episodes of the scripted human (reaction delay, keyboard quantisation), no copilot."""
    from csa_lightning.human import scripted_human

    return scripted_human.main(["--out", str(tmp_path_factory.mktemp("scripted") / "session"), "--episodes", "3"])


def play_headless(folder: Path, keys: list, args: list[str]) -> Path:
    """`play` in `folder`, driven headless (SDL's dummy video driver) by the scripted key events `keys`."""
    from csa_lightning.human import play

    (folder / "keys.json").write_text(json.dumps(keys))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SDL_VIDEODRIVER", "dummy")
        mp.setenv("SDL_AUDIODRIVER", "dummy")
        return play.main(["--config", CONFIG, "--keys", str(folder / "keys.json"), "--out", str(folder / "session"), *args])


@pytest.fixture(scope="module")
def played(tmp_path_factory, student) -> dict:
    """`play` with CSA-dagger at alpha 0.3, driven by KEYS for FRAMES frames."""
    folder = tmp_path_factory.mktemp("play")
    session = play_headless(folder, KEYS, ["--student", student, "--dagger", "--alpha", "0.3", "--max_frames", str(FRAMES),
                                           "--screenshot", str(folder / "shot.png"), "--screenshot_frame", "230"])
    return {"session": session, "screenshot": folder / "shot.png", "student": student}


# --- play ---------------------------------------------------------------------------------------
def test_play_headless_records_every_step_with_its_alpha_and_outcome(played):
    s = load_session(played["session"])
    d, meta = s.data, s.metadata
    n = len(s)
    assert meta["num_transitions"] == n and 100 < n <= FRAMES
    for key, shape in (("observation", (n, 8)), ("goal", (n, 1)), ("pilot_action", (n, 2)), ("copilot_action", (n, 2)),
                       ("action", (n, 2)), (("next", "observation"), (n, 8)), ("alpha", (n,)), ("copilot_on", (n,)), ("time", (n,))):
        assert tuple(d[key].shape) == shape, key
    frame = d["frame"].numpy()
    assert (np.diff(frame) > 0).all() and (np.diff(d["time"].numpy()) > 0).all()
    assert (frame[: meta["episodes"][0]["num_steps"]] == np.arange(meta["episodes"][0]["num_steps"])).all()  # row == frame in episode 0

    # the assistance a row was flown with is what the keys had set by that frame
    alpha, on = d["alpha"].numpy(), d["copilot_on"].numpy()
    expected_alpha = np.select([frame < 10, frame < 20, frame < 30, frame < 250], [0.30, 0.35, 0.30, 0.25], 0.30)
    np.testing.assert_allclose(alpha, expected_alpha, atol=1e-6)
    assert (on == (frame >= 200)).all()
    assert (d["pilot_action"].numpy()[:, 0] == ((frame >= 210) & (frame < 240))).all()  # main engine exactly while held
    assert (d["pilot_action"].numpy()[:, 1] == 0).all()
    changes = [(c["reason"], round(c["alpha"], 2), c["copilot_on"]) for c in meta["alpha_changes"]]
    assert changes == [("start", 0.3, True), ("copilot off", 0.3, False), ("raise", 0.35, False), ("lower", 0.3, False),
                       ("lower", 0.25, False), ("copilot on", 0.25, True), ("raise", 0.3, True)]
    for change in meta["alpha_changes"][2:5]:  # within episode 0, where row == frame
        assert change["row"] == change["step"] and frame[change["row"]] in (10, 20, 30)

    # outcomes: the free fall crashed; flags only on an episode's last row; counts match
    episodes = meta["episodes"]
    assert episodes[0]["outcome"] == "crash" and all(e["outcome"] in (*OUTCOMES, "aborted") for e in episodes)
    last_rows = np.cumsum([e["num_steps"] for e in episodes]) - 1
    done = d["done"].numpy()
    finished = [r for r, e in zip(last_rows, episodes) if e["outcome"] != "aborted"]
    assert set(np.flatnonzero(done)) == set(finished) and d["crash"].numpy()[last_rows[0]]
    assert meta["outcome_counts"]["crash"] == sum(e["outcome"] == "crash" for e in episodes)
    assert all(seeds.stream_of(e["seed"])[0] == "play" for e in episodes)

    # the copilot ran (and was timed) exactly on the assisted rows, and never saw the goal
    assisted = on & (alpha > 0)
    assert assisted.any() and ((d["copilot_ms"].numpy() > 0) == assisted).all()
    np.testing.assert_array_equal(d["action"].numpy(), d["copilot_action"].numpy())
    np.testing.assert_array_equal(d["copilot_action"].numpy()[~assisted], d["pilot_action"].numpy()[~assisted])
    from csa_lightning.copilots.csa import CSACopilot

    copilot = CSACopilot.from_checkpoint(played["student"], dagger=True)
    rows = np.flatnonzero(assisted)
    again = np.stack([copilot.act(d["observation"].numpy()[r], d["pilot_action"].numpy()[r], float(alpha[r])) for r in rows])
    np.testing.assert_allclose(again, d["copilot_action"].numpy()[rows], atol=1e-5)

    timing = meta["frame_time_ms"]
    print(f"\nheadless play, copilot on from frame 200: frame time p50 {timing['p50']:.2f} ms, p99 {timing['p99']:.2f} ms, "
          f"max {timing['max']:.1f} ms, late frames {timing['late_frames']}; copilot latency p50 {meta['copilot_latency_ms']['p50']:.3f} ms")
    assert timing["frames"] == FRAMES and 15.0 < timing["p50"] < 30.0  # paced at the lander's 50 FPS
    assert meta["copilot"]["dagger"] and meta["config"]["path"] == CONFIG and meta["pilot"]["kind"] == "human"


def test_a_session_is_also_a_dataset_and_damage_is_refused(played, tmp_path):
    from csa_lightning.datamodules.integrity import load_dataset

    s = load_session(played["session"])
    assert len(load_dataset(played["session"], s.metadata)) == len(s)  # the collected dataset's fields and checks
    broken = tmp_path / "broken"
    shutil.copytree(played["session"], broken)
    memmap = broken / "tensors" / "pilot_action.memmap"
    memmap.write_bytes(memmap.read_bytes()[:-8])
    with pytest.raises(SessionError, match="truncated"):
        load_session(broken)
    with pytest.raises(SessionError, match="metadata.json is missing"):
        load_session(tmp_path)


def test_play_saves_a_screenshot(played):
    png = played["screenshot"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    target = os.environ.get("CSA_PLAY_SCREENSHOT")  # e.g. /tmp/csa_play_screenshot.png, for a report
    if target:
        shutil.copyfile(played["screenshot"], target)


def test_play_without_a_display_says_how_to_run_it(monkeypatch, tmp_path):
    from csa_lightning.human import play

    for var in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(var, raising=False)
    assert play.display_problem({}, "darwin") is None and play.display_problem({"DISPLAY": ":0"}, "linux") is None
    args = ["--config", CONFIG, "--no_copilot", "--out", str(tmp_path / "session")]
    if sys.platform.startswith("linux"):
        with pytest.raises(SystemExit) as err:
            play.main(args)
        assert "needs a display" in str(err.value) and "SDL_VIDEODRIVER=dummy" in str(err.value)
    monkeypatch.setenv("SDL_VIDEODRIVER", "no-such-driver")  # a display that SDL cannot open: the same advice
    with pytest.raises(SystemExit) as err:
        play.main(args)
    assert "needs a display" in str(err.value) and "SDL:" in str(err.value) and "Traceback" not in str(err.value)
    assert not (tmp_path / "session").exists()


def test_keyboard_and_gamepad_input_become_lander_actions():
    import pygame

    from csa_lightning.human.controls import RAISE, TOGGLE, PilotInput

    pilot = PilotInput(deadzone=0.25)
    key = lambda kind, code: pygame.event.Event(kind, key=code, mod=0, unicode="", scancode=0)  # noqa: E731
    assert pilot.handle(key(pygame.KEYDOWN, pygame.K_UP)) is None
    pilot.handle(key(pygame.KEYDOWN, pygame.K_LEFT))
    np.testing.assert_array_equal(pilot.action(), [1.0, -1.0])
    pilot.handle(key(pygame.KEYUP, pygame.K_LEFT))
    np.testing.assert_array_equal(pilot.action(), [1.0, 0.0])
    pilot.handle(pygame.event.Event(pygame.WINDOWFOCUSLOST))  # no stuck engine when the window loses focus
    np.testing.assert_array_equal(pilot.action(), [0.0, 0.0])
    assert pilot.handle(key(pygame.KEYDOWN, pygame.K_EQUALS)) == RAISE and pilot.handle(key(pygame.KEYDOWN, pygame.K_c)) == TOGGLE
    pilot.handle(pygame.event.Event(pygame.JOYHATMOTION, value=(1, -1), joy=0, instance_id=0, hat=0))
    np.testing.assert_array_equal(pilot.action(), [-1.0, 1.0])
    assert pilot._dead(0.2) == 0.0 and pilot._dead(-1.0) == -1.0 and abs(pilot._dead(0.625) - 0.5) < 1e-9


# --- replay -------------------------------------------------------------------------------------
def test_replay_writes_a_video_and_tensorboard_that_follow_the_recording(played, tmp_path):
    import imageio.v2 as imageio
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from csa_lightning.human import replay

    out, tb = tmp_path / "session.mp4", tmp_path / "tb"
    summary = replay.main([str(played["session"]), "--out", str(out), "--tensorboard", str(tb)])
    s = load_session(played["session"])
    banners = sum(e["num_steps"] > 0 for e in s.metadata["episodes"]) * int(replay.BANNER_S * s.metadata["fps"])
    assert out.stat().st_size > 10_000 and summary["frames"] == len(s) + banners
    assert imageio.get_reader(out).count_frames() == summary["frames"]
    assert summary["max_state_deviation"] < 1e-6  # Box2D replays the recorded actions exactly
    events = EventAccumulator(str(tb), size_guidance={"images": 0, "scalars": 0})
    events.Reload()
    assert "replay/episode_000" in events.Tags()["images"] and "session/alpha" in events.Tags()["scalars"]
    assert len(events.Scalars("session/alpha")) == len(s)


# --- the recorded pilot -------------------------------------------------------------------------
def test_the_recorded_pilot_reproduces_its_recordings(scripted, played):
    from csa_lightning.experts import make_expert
    from csa_lightning.pilots import make_pilot

    sessions = [str(scripted), str(played["session"])]
    expert = make_expert("heuristic", "lander")

    def replayed(pilot, path):
        d = load_session(path).data
        pilot.reset(len(d), 0)
        return pilot.act({"observation": d["observation"].numpy(), "goal": d["goal"].numpy()}), d

    for path in sessions:  # fitted on one session: every recorded state gives its recorded action
        actions, d = replayed(make_pilot("recorded", expert, 0.0, (-1, -1), (1, 1), sessions=[path]), path)
        np.testing.assert_array_equal(actions, d["pilot_action"].numpy())
    # fitted on both: both fly "play" episodes 0, 1, 2, and where they met the very same state (an
    # episode's first state; engines off both ways) with different keys, the first session's wins
    both = make_pilot("recorded", expert, 0.0, (-1, -1), (1, 1), sessions=sessions)
    first, d0 = replayed(both, sessions[0])
    np.testing.assert_array_equal(first, d0["pilot_action"].numpy())
    second, d1 = replayed(both, sessions[1])
    seen = {tuple(r) for r in np.concatenate([d0["observation"].numpy(), d0["goal"].numpy()], 1)}
    fresh = np.array([tuple(r) not in seen for r in np.concatenate([d1["observation"].numpy(), d1["goal"].numpy()], 1)])
    assert fresh.mean() > 0.5
    np.testing.assert_array_equal(second[fresh], d1["pilot_action"].numpy()[fresh])
    scripted_actions = load_session(scripted).data["pilot_action"].numpy()
    assert set(np.unique(scripted_actions)) <= {-1.0, 0.0, 1.0}  # keyboard quantisation
    with pytest.raises(ValueError, match="needs the play sessions"):
        make_pilot("recorded", None, 0.0, (-1, -1), (1, 1))
    with pytest.raises(ValueError, match="takes no option"):
        make_pilot("noisy", None, 0.3, (-1, -1), (1, 1), sessions=sessions)


def test_the_recorded_pilot_runs_in_the_evaluation_protocol(scripted, student, tmp_path):
    from csa_lightning.evaluation.plan import EvaluationPlan, plan_from_settings
    from csa_lightning.evaluation.protocol import evaluate
    from csa_lightning.tasks import Task

    task = Task("lander", {"max_episode_steps": 100}, "heuristic")
    kwargs = {"recorded": {"sessions": [str(scripted)]}}
    plan = EvaluationPlan(task=task, out_dir=str(tmp_path), pilots={"recorded": 0.0, "noisy": 0.3}, pilot_kwargs=kwargs,
                          copilots=("none", "csa", "csa-dagger"), checkpoints={"student": student}, alphas=[0.3], seeds=[0],
                          selection_seeds=[], episodes_per_seed=3, latency_repeats=2, latency_warmup=1)
    rows = evaluate(plan, progress=False)
    recorded = {r["copilot"]: r for r in rows if r["pilot"] == "recorded"}
    assert set(recorded) == {"none", "csa", "csa-dagger"} and all(0 <= r["success_mean"] <= 100 for r in recorded.values())
    report = json.loads((tmp_path / "results.json").read_text())
    assert report["pilot_kwargs"] == kwargs
    # from a config's evaluate: section; the options of a pilot left out by pilot_names go with it
    settings = {"pilots": {"recorded": 0.0, "noisy": 0.3}, "pilot_kwargs": kwargs, "out_dir": str(tmp_path)}
    assert plan_from_settings(task, 0, {}, settings).pilot_kwargs == kwargs
    assert plan_from_settings(task, 0, {}, {**settings, "pilot_names": ["noisy"]}).pilot_kwargs == {}
    with pytest.raises(SystemExit, match="not evaluated"):
        plan_from_settings(task, 0, {}, {**settings, "pilots": {"noisy": 0.3}})


def test_the_scripted_human_lands_sometimes_and_flies_with_a_copilot_schedule(student, tmp_path):
    from csa_lightning.human.scripted_human import main

    path = main(["--out", str(tmp_path / "s"), "--episodes", "2", "--student", student, "--alpha", "0.2",
                 "--alpha_schedule", "0:0.2,50:0.4", "--max_episode_steps", "120"])
    s = load_session(path)
    alpha, on = s.data["alpha"].numpy(), s.data["copilot_on"].numpy()
    assert on.all() and (alpha[:50] == np.float32(0.2)).all() and (alpha[50:] == np.float32(0.4)).all()
    assert [c["row"] for c in s.metadata["alpha_changes"]] == [0, 50]
    assert s.metadata["pilot"]["reaction_steps"] == 10 and s.metadata["clock"].startswith("simulated")


# --- training-time videos -----------------------------------------------------------------------
def test_rollout_callback_logs_videos_on_the_lander_and_not_on_maniskill(student, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torch.utils.tensorboard import SummaryWriter

    from csa_lightning.callbacks import RolloutCallback
    from csa_lightning.copilots.csa import CSACopilot

    def setup(cb, env, expert):
        trainer = SimpleNamespace(datamodule=SimpleNamespace(metadata={"env": env, "expert": expert}))
        cb.setup(trainer, None, "fit")
        return trainer

    assert RolloutCallback().video is None
    setup(peg := RolloutCallback(), "peg", "scripted")
    assert peg.video is False
    with pytest.raises(ValueError, match="does not render"):
        setup(RolloutCallback(video=True), "peg", "scripted")
    cb = RolloutCallback(pilots={"noisy": 0.3}, alphas=[0.3], episodes=1, video_max_steps=20, env_kwargs={"max_episode_steps": 100})
    trainer = setup(cb, "lander", "heuristic")
    assert cb.video is True
    writer = SummaryWriter(str(tmp_path))
    trainer.logger, trainer.global_step = SimpleNamespace(experiment=writer), 3
    module = SimpleNamespace(forward_model=None, training=False, eval=lambda: None, train=lambda mode=True: None,
                             as_copilot=lambda dagger=False: CSACopilot.from_checkpoint(student, dagger=dagger))
    assert cb.log_videos(trainer, module) == 1
    writer.close()
    events = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    events.Reload()
    (image,) = events.Images("video/noisy/csa/alpha_0.3")
    assert image.step == 3 and image.encoded_image_string[:6] == b"GIF89a"


def test_play_has_its_own_seed_stream():
    assert seeds.STREAMS["play"] == 7 and list(seeds.STREAMS)[-1] == "play"
    assert seeds.stream_of(seeds.episode_seeds("play", 3, 1, first=5)[0]) == ("play", 3, 5)


# --- the adaptive copilot in play (issue 14) ------------------------------------------------------
ADAPTIVE_FRAMES = 150
ADAPTIVE_KEYS = [{"frame": 0, "type": "down", "key": "up"}, {"frame": 40, "type": "down", "key": "left"},  # actions that vary
                 {"frame": 60, "type": "press", "key": "-"}, {"frame": 61, "type": "press", "key": "-"},  # cap 1.0 -> 0.9
                 {"frame": 80, "type": "up", "key": "left"}, {"frame": 110, "type": "up", "key": "up"}]


@pytest.fixture(scope="module")
def played_adaptive(tmp_path_factory, student) -> Path:
    """`play --adaptive --dagger` headless: csa-dagger-adaptive, the live alpha its cap (from 1.0)."""
    return play_headless(tmp_path_factory.mktemp("play_adaptive"), ADAPTIVE_KEYS,
                         ["--student", student, "--dagger", "--adaptive", "--adaptive_rule", "gain=1", "--max_frames", str(ADAPTIVE_FRAMES)])


def test_play_adaptive_records_the_alpha_it_chose_under_the_cap(played_adaptive, student):
    from csa_lightning.copilots.adaptive import AdaptiveCSACopilot
    from csa_lightning.copilots.adaptive_rule import AdaptiveRule

    s = load_session(played_adaptive)
    d, meta = s.data, s.metadata
    assert meta["copilot"]["name"] == "csa-dagger-adaptive" and meta["copilot"]["adaptive_rule"]["gain"] == 1.0
    cap, applied, frame = d["alpha"].numpy(), d["applied_alpha"].numpy(), d["frame"].numpy()
    np.testing.assert_allclose(cap, np.where(frame < 60, 1.0, np.where(frame < 61, 0.95, 0.9)), atol=1e-6)  # starts at the rule alone
    assert (applied <= cap + 1e-6).all() and (applied >= 0).all() and len(np.unique(applied)) > 1
    # each row's action and applied alpha are the copilot's, recomputed from what the row recorded
    copilot = AdaptiveCSACopilot.from_checkpoint(student, dagger=True, rule=AdaptiveRule(gain=1.0))
    obs, pilot = d["observation"].numpy(), d["pilot_action"].numpy()
    for r in range(0, len(s), 7):
        np.testing.assert_allclose(copilot.act(obs[r], pilot[r], float(cap[r])), d["copilot_action"].numpy()[r], atol=1e-5)
        assert float(copilot.last_choice.alpha[0]) == pytest.approx(float(applied[r]), abs=1e-6)


def test_a_format_1_session_is_still_read(played, tmp_path):
    """Sessions recorded before applied_alpha existed load with it derived from the setting."""
    old = tmp_path / "old"
    shutil.copytree(played["session"], old)
    meta = json.loads((old / "metadata.json").read_text())
    (old / "metadata.json").write_text(json.dumps({**meta, "format": 1}))
    tensors = json.loads((old / "tensors" / "meta.json").read_text())
    del tensors["applied_alpha"]
    (old / "tensors" / "meta.json").write_text(json.dumps(tensors))
    (old / "tensors" / "applied_alpha.memmap").unlink()
    new, upgraded = load_session(played["session"]).data, load_session(old).data
    np.testing.assert_array_equal(upgraded["applied_alpha"].numpy(), new["applied_alpha"].numpy())
    (old / "metadata.json").write_text(json.dumps({**meta, "format": 99}))
    with pytest.raises(SessionError, match=r"format 99; this version reads formats \[1, 2\]"):
        load_session(old)


@pytest.mark.parametrize("flags, match", [
    (["--adaptive_rule", "gain=1"], "add --adaptive"),
    (["--adaptive", "--adaptive_rule", "gian=1"], r"unknown constant\(s\) \['gian'\]"),
    (["--adaptive", "--adaptive_rule", "gain"], "NAME=V"),
    (["--adaptive", "--no_copilot"], "--no_copilot flies unassisted"),
])
def test_play_refuses_a_bad_adaptive_request_before_the_window_opens(student, monkeypatch, flags, match):
    from csa_lightning.human import play

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setattr(play, "fly", lambda *a, **k: pytest.fail("flew"))
    with pytest.raises(SystemExit, match=match):
        play.main(["--config", CONFIG, "--student", student, *flags])


def test_replay_of_an_adaptive_session_shows_the_applied_alpha_and_its_sigma(played_adaptive, tmp_path):
    from csa_lightning.diffusion.schedule import alpha_to_sigma
    from csa_lightning.human.replay import Replayer, replay

    summary = replay(played_adaptive, out=tmp_path / "adaptive.mp4", tensorboard=False)
    assert (tmp_path / "adaptive.mp4").stat().st_size > 0 and summary["max_state_deviation"] < 1e-4
    s = load_session(played_adaptive)
    d = {k: s.data[k].numpy() for k in ("alpha", "applied_alpha", "sigma")}
    c, row = s.metadata["copilot"], len(s) - 1
    sigma = alpha_to_sigma(float(d["applied_alpha"][row]), c["sigma_min"], c["sigma_max"], c["rho"])
    replayer = Replayer(s)
    try:
        assert replayer._assistance(d, row) == f"cap {d['alpha'][row]:.2f}   applied alpha {d['applied_alpha'][row]:.2f}   sigma {sigma:.3f}"
    finally:
        replayer.close()


def test_the_scripted_human_flies_the_adaptive_copilot(student, tmp_path):
    from csa_lightning.human.scripted_human import main

    s = load_session(main(["--out", str(tmp_path / "s"), "--episodes", "1", "--student", student, "--adaptive",
                           "--max_episode_steps", "60"]))
    alpha, applied = s.data["alpha"].numpy(), s.data["applied_alpha"].numpy()
    assert s.metadata["copilot"]["name"] == "csa-adaptive" and (alpha == 1.0).all() and (applied <= 1.0).all()
    assert s.metadata["copilot"]["effective_gain"] == s.metadata["copilot"]["adaptive_rule"]["gain"]
    with pytest.raises(SystemExit, match="need --student"):
        main(["--out", str(tmp_path / "t"), "--adaptive_rule", "gain=1"])
