"""Calibration of the open parameters: ``python -m examples.toy_car.calibrate [--trigger 1.25 1.15 ...]``.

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

from .config import preset
from .evaluate import metrics, required_deceleration, rollout
from .expert import Expert


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m examples.toy_car.calibrate")
    ap.add_argument("--trigger", type=float, nargs="+", default=[1.25, 1.2, 1.15, 1.1])
    ap.add_argument("--seed", type=int, default=20_000)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = preset("quick")
    print("| trigger [m] | expert per event | required decel. q10 / q50 / q90 | share > 2.5 | "
          "brake -2.4 / -2.5 / -2.6 per event | expert overall at p = 0.3 |")  # fmt: skip
    print("|---|---|---|---|---|---|")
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
        print(f"| {trig} | {per_event:.3f} | {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f} | "
              f"{float((req > cfg.constraints.a_max).float().mean()):.2f} | "
              f"{const[0]:.3f} / {const[1]:.3f} / {const[2]:.3f} | {0.3 * per_event:.3f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
