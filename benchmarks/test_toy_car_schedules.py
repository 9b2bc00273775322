"""The toy car's hierarchical method per penalty schedule at an equal step budget (the quick preset's):
collision rate and total-acceleration violation over the evaluation's 2000 rollouts, seed 0.
With ``--benchmark-disable`` (the CI smoke run) it uses the tiny preset."""

import dataclasses

import pytest
import torch

from examples.toy_car.config import preset
from examples.toy_car.dataset import generate
from examples.toy_car.evaluate import metrics, rollout
from examples.toy_car.train import SCHEDULES, Data, train


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_toy_car_schedule(benchmark, schedule):
    base = preset("tiny" if benchmark.disabled else "quick")
    cfg = dataclasses.replace(base, train=dataclasses.replace(base.train, schedule=schedule))
    data = Data.build(generate(cfg, cfg.demos, seed=0))
    out = {}

    def run():
        policy, alm, _ = train("hierarchical", data, cfg, seed=0, progress=False)
        out["metrics"] = metrics(rollout(policy.act, cfg, seed=20_000), cfg)
        out["report"] = alm.report()

    benchmark.group = "toy car per schedule"
    torch.manual_seed(0)
    benchmark.pedantic(run, rounds=1, iterations=1)
    m, rep = out["metrics"], out["report"]
    benchmark.extra_info.update({
        "schedule": schedule, "collision_rate": m["collision_rate"],
        "acc_violation_step_share": m["acc_violation_step_share"],
        "acc_excess_mean": m["acc_excess_mean"], "offroad_rate": m["offroad_rate"],
        "pedestrian_violation_max": rep.block("pedestrian").violation_max,
        "total_acc_violation_norm": rep.block("total_acc").violation_norm,
    })  # fmt: skip
