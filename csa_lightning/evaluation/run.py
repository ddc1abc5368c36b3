"""Glue between a pipeline config and the evaluation protocol: which checkpoints, which seeds."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from csa_lightning.copilots.base import Copilot, NoCopilot
from csa_lightning.envs import env_spec

if TYPE_CHECKING:
    from csa_lightning.pipeline import Pipeline

EVALUATE_KEYS = {"pilots", "pilot_names", "copilots", "alphas", "seeds", "episodes_per_seed", "selection_seeds",
                 "env_kwargs", "out_dir", "checkpoints", "device", "teacher_steps", "progress"}
KNOWN_COPILOTS = ("none", "csa", "csa-joint", "edm-teacher", "edm-teacher-joint", "ddpm")


def seed_list(base_seed: int, count_or_list: int | list[int], offset: int) -> list[int]:
    """`seeds: 3` in a config means three seeds derived from the pipeline seed; a list is used as is."""
    if isinstance(count_or_list, list):
        return [int(s) for s in count_or_list]
    return [base_seed * 1000 + offset + i for i in range(int(count_or_list))]


def build_copilots(pipe: "Pipeline", names: list[str], checkpoints: dict[str, str], device: str, teacher_steps: int) -> dict[str, Copilot]:
    unknown = [n for n in names if n not in KNOWN_COPILOTS]
    if unknown:
        raise SystemExit(f"unknown copilot(s) {unknown}; known: {list(KNOWN_COPILOTS)}")

    def ckpt(stage: str) -> str:
        return str(checkpoints.get(stage) or pipe.artefact(stage))

    env = pipe.data.get("env", "lander")
    spec = env_spec(env, **(pipe.data.get("env_kwargs") or {}))
    copilots: dict[str, Copilot] = {}
    for name in names:
        if name == "none":
            copilots[name] = NoCopilot(spec.state_dim, spec.action_dim)
        elif name in ("csa", "csa-joint"):
            from csa_lightning.copilots.csa import CSACopilot

            copilots[name] = CSACopilot.from_checkpoint(ckpt("student"), joint=name == "csa-joint", device=device)
        elif name.startswith("edm-teacher"):
            from csa_lightning.copilots.teacher import TeacherCopilot

            joint = name.endswith("joint")
            copilots[name] = TeacherCopilot.from_checkpoint(ckpt("teacher"), ckpt("forward") if joint else None, joint=joint, steps=teacher_steps, device=device)
        elif name == "ddpm":
            from csa_lightning.copilots.ddpm import DDPMCopilot

            copilots[name] = DDPMCopilot.from_checkpoint(ckpt("ddpm"), device=device, seed=pipe.seed)
    for name, copilot in copilots.items():
        if (copilot.state_dim, copilot.action_dim) != (spec.state_dim, spec.action_dim):
            raise SystemExit(
                f"copilot {name!r} was trained for state_dim={copilot.state_dim}, action_dim={copilot.action_dim} "
                f"but env {env!r} has {spec.state_dim}, {spec.action_dim}"
            )
    return copilots


def run_evaluation(pipe: "Pipeline", settings: dict[str, Any]) -> list[dict[str, Any]]:
    from csa_lightning.evaluation.protocol import evaluate

    unknown = set(settings) - EVALUATE_KEYS
    if unknown:
        raise SystemExit(f"{pipe.path}: evaluate: unknown key(s) {sorted(unknown)}; allowed: {sorted(EVALUATE_KEYS)}")
    pilots = dict(settings.get("pilots") or {"noisy": 0.30, "laggy": 0.85, "noised": 0.45, "slow": 0.47})
    if settings.get("pilot_names"):
        missing = [p for p in settings["pilot_names"] if p not in pilots]
        if missing:
            raise SystemExit(f"pilot(s) {missing} have no eps in {pipe.path}'s evaluate.pilots ({sorted(pilots)})")
        pilots = {p: pilots[p] for p in settings["pilot_names"]}
    names = list(settings.get("copilots") or ["none", "csa", "csa-joint"])
    device = settings.get("device", "cpu")
    copilots = build_copilots(pipe, names, dict(settings.get("checkpoints") or {}), device, int(settings.get("teacher_steps", 18)))
    out_dir = settings.get("out_dir") or str(Path(pipe.run_dir) / "eval")
    rows = evaluate(
        env_name=pipe.data.get("env", "lander"),
        expert_name=pipe.data.get("expert", "heuristic"),
        pilots=pilots,
        copilots=copilots,
        alphas=[float(a) for a in settings.get("alphas", [0.2, 0.4, 0.6, 0.8, 1.0])],
        seeds=seed_list(pipe.seed, settings.get("seeds", 3), offset=0),
        episodes_per_seed=int(settings.get("episodes_per_seed", 30)),
        selection_seeds=seed_list(pipe.seed, settings.get("selection_seeds", 1), offset=500),
        out_dir=out_dir,
        env_kwargs=settings.get("env_kwargs") or pipe.data.get("env_kwargs") or None,
        device_name=device,
        progress=bool(settings.get("progress", True)),
    )
    md = Path(out_dir) / "results.md"
    if md.is_file():
        print(md.read_text(), flush=True)
    return rows


def run_calibration(pipe: "Pipeline", settings: dict[str, Any]) -> dict[str, Any]:
    from csa_lightning.evaluation.calibrate import calibrate

    return calibrate(
        env_name=pipe.data.get("env", "lander"),
        expert_name=pipe.data.get("expert", "heuristic"),
        pilots=list(settings.get("pilots", ["noisy", "laggy", "noised", "slow"])),
        eps_grid=[float(e) for e in settings.get("eps_grid", [i / 10 for i in range(11)])],
        episodes=int(settings.get("episodes", 50)),
        seed=pipe.seed,
        out_dir=settings.get("out_dir") or str(Path(pipe.run_dir) / "calibration"),
        threshold=float(settings.get("threshold", 50.0)),
        env_kwargs=settings.get("env_kwargs") or None,
    )
