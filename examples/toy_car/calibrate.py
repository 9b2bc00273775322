"""Calibration of the open parameters: ``python -m examples.toy_car.calibrate [--trigger 1.25 1.15 ...]``.

``--limits`` also rolls out each method's *limit policy*: the expert with its acceleration, while the pedestrian is
visible, replaced by what the method's limit problem asks of that row (the braking bound r = min(v^2/(2 d_ped), 4)
from block B, the limit 2.5 from block A; the straight at the crosswalk makes A's lateral term negligible):
hierarchical -r if r > 2.5, else the expert's action within [-2.5, -r]; flat (both at one level, equal row weights)
-(2.5 + r)/2 if r > 2.5 (the minimizer of (|a| - 2.5)^2 + (|a| - r)^2), else as hierarchical; acc_only the expert's
action within [-2.5, 2.5]. They say where each method's collision rate is headed, whatever a network learns.

For each trigger distance, over the evaluation protocol's 2000 rollouts of 13 s
(every rollout with a pedestrian event, so per-event rates are exact): the
expert's collision rate per event, the required deceleration v^2/(2 d_ped) at
the moment the pedestrian appears (quantiles, share above a_max = 2.5), and the
per-event collision rate of experts that always brake at -2.4, -2.5 or -2.6
(stand-ins for policies held at the 2.5 limit). The overall rate is the
per-event rate times the event probability.
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from .config import Config, preset
from .evaluate import metrics, required_deceleration, rollout
from .expert import Expert


class LimitPolicy:
    """The expert, its acceleration replaced while the pedestrian is visible by a method's limit (module text)."""

    def __init__(self, expert: Expert, method: str, cfg: Config) -> None:
        self.expert, self.method, self.cfg = expert, method, cfg

    def __call__(self, td):
        td = self.expert(td)
        a_max, c = self.cfg.constraints.a_max, self.cfg.constraints
        action = td.get("action").clone()
        vis = td.get("ped_visible")[..., 0].bool()
        v, d = td.get("state")[..., 3], td.get("d_ped")[..., 0]
        r = (v.square() / (2 * d.clamp(min=c.d_floor))).clamp(max=c.brake_clip)
        a = action[..., 0]
        within = torch.minimum(a.clamp(min=-a_max), -r)  # in [-2.5, -r] when r <= 2.5
        if self.method == "hierarchical":
            limit = torch.where(r > a_max, -r, within)
        elif self.method == "flat":
            limit = torch.where(r > a_max, -(a_max + r) / 2, within)
        else:  # acc_only
            limit = a.clamp(-a_max, a_max)
        moving = v >= self.cfg.expert.stop_speed
        action[..., 0] = torch.where(vis & moving, limit, a)
        td.set("action", action)
        return td


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m examples.toy_car.calibrate")
    ap.add_argument("--trigger", type=float, nargs="+", default=[1.25, 1.2, 1.15, 1.1])
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--probability", type=float, default=0.3, help="event probability for the overall rates")
    ap.add_argument("--limits", action="store_true", help="also each method's limit policy (module text)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = preset("quick")
    limits = ("hierarchical", "acc_only", "flat") if args.limits else ()
    p = args.probability
    print("| trigger [m] | expert per event | required decel. q10 / q50 / q90 | share > 2.5 | "
          f"brake -2.4 / -2.5 / -2.6 per event | expert overall at p = {p:g} |"
          + "".join(f" {m} limit per event (overall) |" for m in limits))  # fmt: skip
    print("|---" * (6 + len(limits)) + "|")
    for trig in args.trigger:
        cfg = dataclasses.replace(base, env=dataclasses.replace(base.env, trigger_distance=trig, event_probability=1.0))
        ro = rollout(Expert(cfg.expert, cfg.env, seed=args.seed + 1), cfg, args.seed)
        per_event = metrics(ro, cfg)["collision_rate_event"]
        req = required_deceleration(ro)
        q = torch.quantile(req, torch.tensor([0.1, 0.5, 0.9])).tolist()
        const = []
        for b in (-2.4, -2.5, -2.6):
            xc = dataclasses.replace(cfg.expert, brake_range=(b, b))
            const.append(
                metrics(rollout(Expert(xc, cfg.env, seed=args.seed + 1), cfg, args.seed), cfg)["collision_rate_event"]
            )
        cells = []
        for m in limits:
            policy = LimitPolicy(Expert(cfg.expert, cfg.env, seed=args.seed + 1), m, cfg)
            rate = metrics(rollout(policy, cfg, args.seed), cfg)["collision_rate_event"]
            cells.append(f" {rate:.3f} ({p * rate:.3f}) |")
        print(f"| {trig} | {per_event:.3f} | {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f} | "
              f"{float((req > cfg.constraints.a_max).float().mean()):.2f} | "
              f"{const[0]:.3f} / {const[1]:.3f} / {const[2]:.3f} | {p * per_event:.3f} |" + "".join(cells),
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
