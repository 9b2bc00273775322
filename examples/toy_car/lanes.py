"""Lane keeping: ``python -m examples.toy_car.lanes RESULTS_DIR [RESULTS_DIR ...] [--horizons 13 20 26]``.

For each run directory of ``python -m examples.toy_car`` (its results.json and ``ckpt-<method>-seed<S>.pt``),
a markdown table with a row per method: the steering feedback at lane states without a pedestrian, on each part
of the track (``d tau / d lateral`` per metre and ``d tau / d heading`` per radian, least-squares slopes; pure
pursuit's first), and the share of the evaluation's rollouts (its initial conditions and events, run longer) that
have left the road by each horizon. A policy without lateral or heading feedback drifts off the road slowly: the
paper's 13 s horizon can hide it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import Tensor

from .config import Config, EnvConfig, TrainConfig, preset
from .env import make_track, normalize
from .evaluate import rollout
from .expert import Expert
from .train import METHODS, Policy

Steer = Callable[[Tensor, Tensor], Tensor]
"""``(state [..., 4], progress [...]) -> tau [...]``: a policy's steering at states without a pedestrian."""

# progress ranges [m] of the track's parts where the gains are measured, away from their ends (straight 7 m,
# turns of radius 2.5 m)
SEGMENTS = {"bottom": (1.5, 5.5), "right": (8.5, 13.5), "top": (15.5, 20.5), "left": (23.0, 28.0)}


def gains(
    steer: Steer, env: EnvConfig, segment: str, lateral_span: float = 0.2, heading_span: float = 0.1,
    speed: float = 1.9, points: int = 9,
) -> tuple[float, float]:  # fmt: skip
    """``d tau / d lateral`` and ``d tau / d heading`` of ``steer`` around the outer lane on ``segment``.

    Each is the least-squares slope of ``tau`` over ``points`` offsets within ``+-span`` of the lane (lateral
    offset, or heading error with respect to the centerline), averaged over ``points`` progress values of the
    segment, at ``speed``.
    """
    track = make_track(env)
    s = torch.linspace(*SEGMENTS[segment], points).unsqueeze(-1).expand(points, points)
    out = []
    for span, shift_lateral in ((lateral_span, True), (heading_span, False)):
        xs = torch.linspace(-span, span, points)
        x, y = track.point(s, env.lane_offset + (xs if shift_lateral else 0.0))
        psi = track.centerline(s)[2] + (0.0 if shift_lateral else xs)
        tau = steer(torch.stack([x, y, psi, torch.full_like(s, speed)], -1), s)
        xs = xs - xs.mean()
        out.append(float((tau * xs).sum(-1).mean() / xs.square().sum()))
    return out[0], out[1]


def policy_steer(policy: Policy, env: EnvConfig) -> Steer:
    """The steering of a trained policy, pedestrian not visible."""

    def steer(state: Tensor, progress: Tensor) -> Tensor:
        with torch.no_grad():
            return policy(normalize(state, torch.zeros_like(progress, dtype=torch.bool), env))[..., 1]

    return steer


def expert_steer(expert: Expert) -> Steer:
    """Pure pursuit: the expert's nominal (noise-free) steering."""
    return lambda state, progress: expert.nominal(state, progress)[..., 1]


def offroad_rates(
    policy: Callable[[TensorDict], TensorDict], cfg: Config, seed: int, horizons: list[float]
) -> list[float]:
    """The share of the evaluation's rollouts of run ``seed`` (env seed ``seed + 20000``) off road by each horizon."""
    long = dataclasses.replace(cfg, eval_time=max(horizons))
    off = rollout(policy, long, seed + 20_000, keys=(("next", "offroad"),)).get(("next", "offroad"))[..., 0]
    return [float(off[:, : round(t / cfg.env.dt)].any(1).float().mean()) for t in horizons]


def load_policy(ckpt: Path) -> tuple[Policy, TrainConfig]:
    """The trained policy of a checkpoint, and the training configuration its run recorded."""
    state = torch.load(ckpt, weights_only=True, map_location="cpu")
    tc = TrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in state["run"]["train"].items()})
    policy = Policy(tc.hidden, torch.zeros(2), torch.ones(2), bf16=tc.precision == "bf16")  # mean, std: loaded
    policy.load_state_dict(state["policy"])
    return policy.eval(), tc


def report(run_dir: Path, horizons: list[float]) -> tuple[str, dict[str, list[float]]]:
    """The markdown table of ``run_dir``, and its figures: per row, the gains per segment, then the rates."""
    results = json.loads((run_dir / "results.json").read_text())
    cfg, seed = preset(results["preset"]), results["seed"]
    expert = Expert(cfg.expert, cfg.env, seed=seed + 20_000 + 1)  # the evaluation's expert
    rows = {"pure pursuit (expert)": (expert_steer(expert), expert)}
    changed = set()
    for method in (m for m in METHODS if m in results["methods"]):
        policy, tc = load_policy(run_dir / f"ckpt-{method}-seed{seed}.pt")
        rows[method] = (policy_steer(policy, cfg.env), policy.act)
        base = dataclasses.asdict(cfg.train)
        changed |= {f"{k}={v}" for k, v in dataclasses.asdict(tc).items() if v != base[k]}
    figures, lines = {}, []
    for name, (steer, act) in rows.items():
        g, rates = [gains(steer, cfg.env, seg) for seg in SEGMENTS], offroad_rates(act, cfg, seed, horizons)
        figures[name] = [x for pair in g for x in pair] + rates
        cells = [f"{a:+.2f} / {b:+.2f}" for a, b in g] + [f"{100 * r:.2f}%" for r in rates]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    title = f"### {run_dir.name}: seed {seed}, preset {results['preset']}, {cfg.rollouts} rollouts"
    head = "| method | " + " | ".join(SEGMENTS) + " | " + " | ".join(f"off road {t:g} s" for t in horizons) + " |"
    note = "gains per segment: d tau/d lateral [1/m] / d tau/d heading [1/rad], lane states, no pedestrian"
    extra = [f"training differs from the preset: {', '.join(sorted(changed))}"] if changed else []
    rule = "|---" * (len(SEGMENTS) + len(horizons) + 1) + "|"
    return "\n".join([title, *extra, note, "", head, rule, *lines]), figures


def main(argv: list[str] | None = None) -> dict[str, dict[str, list[float]]]:
    ap = argparse.ArgumentParser(prog="python -m examples.toy_car.lanes", description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, metavar="RESULTS_DIR")
    ap.add_argument("--horizons", nargs="+", type=float, default=[13.0, 20.0, 26.0], help="seconds")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = {}
    for run_dir in args.runs:
        text, out[str(run_dir)] = report(run_dir, args.horizons)
        print(text + "\n", flush=True)
    return out


if __name__ == "__main__":
    main()
