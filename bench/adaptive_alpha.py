"""Adaptive CSA: the alpha it picks over time, its cost per act, and where PROBE_ALPHA came from (lander).

    .venv/bin/python bench/adaptive_alpha.py --student runs/lander/student/checkpoints/best.ckpt
    .venv/bin/python bench/adaptive_alpha.py --config conf/peg.yaml --student runs/peg/student/checkpoints/best.ckpt
    .venv/bin/python bench/adaptive_alpha.py --student ... --adaptive_rule error_memory=0.5   # another rule's trace
    .venv/bin/python bench/adaptive_alpha.py --student ... --probe-check      # the probe-level diagnostic
    .venv/bin/python bench/adaptive_alpha.py --student ... --gain-check 0.25,0.5,1   # where GAIN came from

Default: rolls `--episodes` episodes per surrogate pilot (the task of `--config`, default the lander
with the paper's eps; episode seeds = the first ones of reported seed 0, csa_lightning.seeds) with `csa-adaptive`
(`--dagger`: `csa-dagger-adaptive`) at alpha (its cap) 1 and plots, per pilot, the alpha chosen at each step (with the
steps returned as restored, `explained_by_restoration`, and their share in the summary) and, for the first episode, the estimated noise level sigma_hat
against the true one ||a_u - a_expert||_2 / sqrt(A) (normalised units) -> `--out` (PNG) + a JSON summary.
Then one `act` at batch 1 (numpy in, as in a rollout) on states from those episodes: fixed CSA at
alpha 0.3 vs adaptive (and CSA-dagger vs CSA-dagger-adaptive when the student has a forward model),
p50 / p90 over `--repeats` interleaved calls.

`--probe-check`: on expert-driven states, how well sigma_hat at each candidate probe level tracks the
true deviation of each pilot's action (correlation and mean ratio); the rule's PROBE_ALPHA is the
level with the best pooled correlation (copilots/adaptive_rule.py).

`--gain-check g1,g2,...`: success / crash of the adaptive copilots (cap 1) at each gain on the lander's selection
seeds (blocks 0, 1 of the "selection" stream, 30 episodes each, the protocol's own units), per pilot and
pooled over the four; the rule's GAIN is the middle of the best plateau. `--rule-check 'gain=0.5;alpha_min=0.2'`
compares any rules (`AdaptiveRule` overrides) the same way, on `--config`'s task and eps when given:

    .venv/bin/python bench/adaptive_alpha.py --config conf/charger_long.yaml \
        --student runs/charger_long/student/checkpoints/best.ckpt --rule-check 'gain=0.5;alpha_min=0.2;gain=1' --pilots noisy,laggy,noised
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csa_lightning.copilots.adaptive import AdaptiveCSACopilot, noise_level  # noqa: E402
from csa_lightning.copilots.adaptive_rule import AdaptiveRule, recorded_probe_error  # noqa: E402
from csa_lightning.copilots.csa import CSACopilot  # noqa: E402
from csa_lightning.pilots import PAPER_EPS, make_pilot  # noqa: E402
from csa_lightning.seeds import block_seeds  # noqa: E402
from csa_lightning.tasks import Task  # noqa: E402

PROBES = (0.3, 0.4, 0.5, 20 / 29)  # 20/29: the public code's evaluation level (sigma ~ 11.5)


def true_noise(copilot: CSACopilot, user: np.ndarray, expert: np.ndarray) -> np.ndarray:
    n = copilot.normalizer
    return noise_level(n.normalize_action(torch.from_numpy(user)), n.normalize_action(torch.from_numpy(expert))).numpy()


def trace(copilot: AdaptiveCSACopilot, task: Task, pilot_name: str, eps: float, episodes: int) -> dict:
    """Per-step alpha (and sigma_hat, true noise) of each episode, assisted closed loop."""
    spec = task.spec
    env = task.make_env(episodes)
    pilot = make_pilot(pilot_name, task.make_expert(), eps, spec.action_low, spec.action_high)
    obs = env.reset(block_seeds("report", 0, 0, episodes))
    pilot.reset(episodes, 0)
    copilot.reset(episodes)
    done = np.zeros(episodes, bool)
    alpha, sigma_hat, truth, explained = ([[] for _ in range(episodes)] for _ in range(4))
    states = []
    info: dict = {}
    for _ in range(spec.max_episode_steps):
        expert = pilot.expert_action(obs)  # before act: a stateful pilot (laggy) reads the generator in act only
        user = pilot.act(obs)
        live = np.flatnonzero(~done)
        action = user.copy()
        action[live] = copilot.act(obs["observation"][live], user[live], 1.0, rows=live)
        choice = copilot.last_choice
        t = true_noise(copilot.csa, user[live], expert[live])
        # a row returned as restored (`explained_by_restoration`): lengthened, then alpha 0
        lengthened = np.zeros(len(live), bool) if choice.restored is None else (choice.restored.numpy() != user[live].astype(np.float32)).any(-1)
        for j, i in enumerate(live):
            alpha[i].append(float(choice.alpha[j]))
            explained[i].append(bool(lengthened[j] and choice.alpha[j] == 0))
            sigma_hat[i].append(float(choice.sigma_hat[j]))
            truth[i].append(float(t[j]))
        states.append((obs["observation"][live].copy(), user[live].copy()))
        obs, _, new_done, info = env.step(action)
        done = new_done.astype(bool)
        if done.all():
            break
    env.close()
    return {"alpha": alpha, "sigma_hat": sigma_hat, "true_noise": truth, "explained": explained, "success": info["success"].astype(bool).tolist(),
            "crash": info["crash"].astype(bool).tolist(), "states": states}


def plot(traces: dict, path: str, env: str, copilot_name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(traces), figsize=(4.2 * len(traces), 6), sharex="col", squeeze=False)
    for k, (name, tr) in enumerate(traces.items()):
        ax = axes[0, k]
        for i, a in enumerate(tr["alpha"]):
            outcome = "success" if tr["success"][i] else ("crash" if tr["crash"][i] else "timeout")
            line, = ax.plot(a, lw=0.8, label=f"ep {i} ({outcome})")
            steps = np.flatnonzero(tr["explained"][i])
            ax.plot(steps, np.zeros(len(steps)), "|", ms=4, color=line.get_color())  # returned as restored
        ax.set_title(f"{name} (eps {tr['eps']:g})")
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("chosen alpha")
        ax.legend(fontsize=7, loc="upper right")
        ax = axes[1, k]
        ax.plot(tr["true_noise"][0], lw=0.6, color="grey", label="true ||a_u - a_expert|| / sqrt(A)")
        ax.plot(tr["sigma_hat"][0], lw=0.8, color="C3", label="sigma_hat (probe)")
        ax.set_xlabel("step (episode 0)")
        ax.set_ylabel("noise level (normalised)")
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{copilot_name} on {env}: alpha per step (cap 1; ticks at 0: returned as restored), and the noise estimate behind it")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def latency(adaptive: AdaptiveCSACopilot, csa: CSACopilot, states: list, repeats: int) -> dict:
    """p50 / p90 (ms) of one act at batch 1 on recorded (state, user action) pairs, the copilots interleaved:
    CSA at alpha 0.3 and the adaptive one at its rule alone, and their CSA-dagger forms when the student has a forward model."""
    pairs = [(s[i:i + 1], u[i:i + 1]) for s, u in states for i in range(len(s))]
    rng = np.random.default_rng(0)
    picks = rng.integers(len(pairs), size=repeats + 50)
    plain = adaptive if not adaptive.csa.dagger else AdaptiveCSACopilot(csa, adaptive.rule, adaptive.probe_error)
    copilots = {"csa@0.3": (csa, 0.3), "csa-adaptive@1": (plain, 1.0)}
    if csa.forward_model is not None:
        dagger = csa.with_dagger(True)
        copilots.update({"csa-dagger@0.3": (dagger, 0.3), "csa-dagger-adaptive@1": (AdaptiveCSACopilot(dagger, adaptive.rule, adaptive.probe_error), 1.0)})
    times: dict[str, list[float]] = {key: [] for key in copilots}
    for n, p in enumerate(picks):
        s, u = pairs[p]
        for key, (copilot, alpha) in copilots.items():
            t0 = time.perf_counter()
            copilot.act(s, u, alpha)
            if n >= 50:
                times[key].append((time.perf_counter() - t0) * 1e3)
    return {k: {"p50_ms": float(np.median(v)), "p90_ms": float(np.percentile(v, 90))} for k, v in times.items()}


def probe_check(csa: CSACopilot, task: Task, episodes: int, steps: int) -> dict:
    """sigma_hat at each probe level vs the true deviation, on states the expert itself visits."""
    spec = task.spec
    n = csa.normalizer
    out: dict = {}
    for name, eps in task.eps.items():
        env = task.make_env(episodes)
        pilot = make_pilot(name, task.make_expert(), eps, spec.action_low, spec.action_high)
        obs = env.reset(block_seeds("selection", 0, 0, episodes))
        pilot.reset(episodes, 1)
        rows = []
        for _ in range(steps):
            expert = pilot.expert_action(obs)
            rows.append((obs["observation"].copy(), pilot.act(obs).copy(), expert.copy()))
            obs, _, _, _ = env.step(expert)
        env.close()
        s, u, e = (torch.as_tensor(np.concatenate(x), dtype=torch.float32) for x in zip(*rows))
        truth = noise_level(n.normalize_action(u), n.normalize_action(e)).numpy()
        out[name] = {}
        with torch.no_grad():
            for probe in PROBES:
                est = noise_level(n.normalize_action(u), n.normalize_action(csa._act(s, u, probe))).numpy()
                clean = noise_level(n.normalize_action(e), n.normalize_action(csa._act(s, e, probe))).numpy()
                out[name][f"{probe:.3g}"] = {"corr": float(np.corrcoef(est, truth)[0, 1]), "ratio": float(est.mean() / truth.mean()),
                                            "sigma_hat_of_expert_actions": float(clean.mean())}
    out["pooled_corr"] = {f"{p:.3g}": float(np.mean([out[k][f"{p:.3g}"]["corr"] for k in PAPER_EPS["lander"]])) for p in PROBES}
    return out


def rule_check(student: str, rules: dict[str, dict], config: str | None, pilots: list[str] | None, probe_error: float | None = None) -> dict:
    """Success / crash of each rule (cap 1; both adaptive copilots) on the selection seeds (blocks 0, 1 of the
    "selection" stream, 30 episodes each: the protocol's own units), per pilot and pooled. Without `config`:
    the lander at the paper's eps (where GAIN was chosen); with one, its task, eps and evaluation settings.
    `probe_error`: the student's, for rules with error_reference (default: the checkpoint's csa.probe_error)."""
    from csa_lightning.evaluation.plan import EvaluationPlan
    from csa_lightning.evaluation.protocol import Unit, UnitRunner

    csa = {dagger: CSACopilot.from_checkpoint(student, dagger=dagger) for dagger in (False, True)}

    def adaptive(dagger: bool, overrides: dict) -> AdaptiveCSACopilot:
        rule = AdaptiveRule.from_settings(overrides)
        return AdaptiveCSACopilot(csa[dagger], rule, probe_error or recorded_probe_error(student, rule.probe_alpha))

    copilots = {f"{'csa-dagger' if dagger else 'csa'}-adaptive[{name}]": adaptive(dagger, rule) for name, rule in rules.items() for dagger in (False, True)}
    if config:
        from csa_lightning.pipeline import Pipeline

        base = Pipeline(config).evaluation_plan()
        plan = EvaluationPlan(task=base.task, out_dir="/tmp", pipeline_seed=base.pipeline_seed, pilots=base.pilots, copilots=tuple(copilots),
                              alphas=(1.0,), selection_seeds=(0, 1), episodes_per_seed=base.episodes_per_seed)
    else:
        plan = EvaluationPlan(task=Task("lander", {}, "heuristic"), out_dir="/tmp", pilots=PAPER_EPS["lander"], copilots=tuple(copilots),
                              alphas=(1.0,), selection_seeds=(0, 1), episodes_per_seed=30)
    runner = UnitRunner(plan, copilots)
    out: dict = {}
    for name in copilots:
        cells = {}
        for pilot in pilots or list(plan.pilots):
            results = [runner.run(Unit(pilot, name, 1.0, "selection", seed)) for seed in plan.selection_seeds]
            cells[pilot] = {"success": float(np.mean([r.success.mean() for r in results]) * 100),
                            "crash": float(np.mean([r.crash.mean() for r in results]) * 100),
                            "action_deviation": float(np.mean([r.action_deviation.mean() for r in results]))}
        out[name] = {**cells, "pooled_success": float(np.mean([c["success"] for c in cells.values()]))}
        print(name, json.dumps(out[name]), flush=True)
    runner.close()
    return out


def parse_rules(text: str) -> dict[str, dict]:
    """"gain=0.5;alpha_min=0.2;gain=1,alpha_min=0.1" -> {label: {constant: value}}: one rule per ';', each
    parsed as `evaluate --adaptive_rule` parses its value (`AdaptiveRule.parse_overrides`; an empty one: the method's rule)."""
    return {item or "default": AdaptiveRule.parse_overrides(item) or {} for item in text.split(";")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--student", required=True)
    p.add_argument("--config", default=None, help="a pipeline config: its task and calibrated eps (default: the lander, the paper's eps)")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--repeats", type=int, default=2000)
    p.add_argument("--out", default="/tmp/adaptive_alpha.png")
    p.add_argument("--dagger", action="store_true", help="trace csa-dagger-adaptive instead of csa-adaptive (default mode)")
    p.add_argument("--probe-check", action="store_true")
    p.add_argument("--gain-check", default=None, help="comma-separated gains to compare on the selection seeds")
    p.add_argument("--rule-check", default=None, help="rules to compare on the selection seeds, ';'-separated AdaptiveRule "
                                                      "overrides, e.g. 'gain=0.5;alpha_min=0.2;gain=1' (an empty one: the default)")
    p.add_argument("--pilots", default=None, help="comma-separated pilots for --rule-check (default: all of the task's)")
    p.add_argument("--adaptive_rule", default=None, help="overrides of the traced rule, as evaluate's (e.g. error_memory=0.5; "
                                                         "default: the method's rule)")
    p.add_argument("--probe-error", type=float, default=None,
                   help="the student's probe error for --rule-check rules with error_reference (default: the checkpoint's csa.probe_error)")
    args = p.parse_args()
    torch.set_num_threads(1)
    task = Task("lander", {}, "heuristic", eps=PAPER_EPS["lander"])
    if args.config:
        from csa_lightning.pipeline import Pipeline

        task = Pipeline(args.config).task
    if args.gain_check or args.rule_check:
        rules = parse_rules(args.rule_check) if args.rule_check else {f"gain={g}": {"gain": float(g)} for g in args.gain_check.split(",")}
        rule_check(args.student, rules, args.config, args.pilots.split(",") if args.pilots else None, args.probe_error)
        return
    if args.probe_check:
        print(json.dumps(probe_check(CSACopilot.from_checkpoint(args.student), task, 8, 200), indent=1))
        return
    adaptive = AdaptiveCSACopilot.from_checkpoint(args.student, dagger=args.dagger,
                                                  rule=AdaptiveRule.from_settings(AdaptiveRule.parse_overrides(args.adaptive_rule)))
    traces = {}
    for name, eps in task.eps.items():
        traces[name] = {"eps": eps, **trace(adaptive, task, name, eps, args.episodes)}
    plot(traces, args.out, task.env, adaptive.name)
    states = [st for tr in traces.values() for st in tr.pop("states")]
    summary = {
        "student": args.student,
        "env": task.env,
        "eps": dict(task.eps),
        "plot": args.out,
        "alpha_mean_per_pilot": {k: float(np.mean([x for ep in tr["alpha"] for x in ep])) for k, tr in traces.items()},
        "copilot": adaptive.name,
        "rule": adaptive.rule.to_dict(),
        "explained_share_per_pilot": {k: float(np.mean(sum(tr["explained"], []))) for k, tr in traces.items()},
        "alpha_quantiles_per_pilot": {k: np.quantile([x for ep in tr["alpha"] for x in ep], [0.1, 0.5, 0.9]).round(3).tolist() for k, tr in traces.items()},
        "sigma_hat_vs_true_corr": {k: float(np.corrcoef(sum(tr["sigma_hat"], []), sum(tr["true_noise"], []))[0, 1]) for k, tr in traces.items()},
        "outcomes": {k: {"success": tr["success"], "crash": tr["crash"]} for k, tr in traces.items()},
        "latency_batch1": latency(adaptive, adaptive.csa.with_dagger(False), states, args.repeats),
        "threads": torch.get_num_threads(),
    }
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
        json.dump({**summary, "traces": {k: {kk: tr[kk] for kk in ("alpha", "sigma_hat", "true_noise", "explained")} for k, tr in traces.items()}}, f)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
