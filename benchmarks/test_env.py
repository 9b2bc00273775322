"""The toy-car env: 2000 batched rollouts of 260 steps with a trivial policy, against a plain torch loop of the
same dynamics (bicycle step, progress, pedestrian trigger and collision flags) that records the same per-step
outputs an evaluation reads (a rollout is for its trajectories); dataset generation."""

import pytest
import torch

from examples.toy_car.config import preset
from examples.toy_car.env import ToyCarEnv, bicycle_step, free_distance, front_midpoint, overlaps

CFG = preset("quick")
B, STEPS = 2000, 260


def trivial(td):
    return td.set("action", torch.zeros(B, 2))


def env_rollout():
    env = ToyCarEnv(CFG.env, batch_size=B, max_steps=STEPS, seed=0)

    def run():
        with torch.no_grad():
            env.rollout(STEPS, policy=trivial, break_when_any_done=False)

    return run


def plain_loop():
    env = ToyCarEnv(CFG.env, batch_size=B, max_steps=STEPS, seed=0)
    cfg, track, ped = env.cfg, env.track, env.ped
    start = env.reset()

    def run():
        """The same transitions, and the same per-step record an evaluation reads, stacked at the end."""
        state = start["state"].clone()
        collided = torch.zeros(B, dtype=torch.bool)
        action = torch.zeros(B, 2)
        record = []
        for _ in range(STEPS):
            state = bicycle_step(state, action, cfg.dt, cfg.wheelbase)
            fx, fy = front_midpoint(state, cfg)
            s_front, _ = track.project(fx, fy)  # the trigger's progress gap
            progress, lat = track.project(state[:, 0], state[:, 1])
            hit = overlaps(state, cfg, ped)
            collided = collided | hit
            record.append((state, action, free_distance(state, cfg, ped), progress, lat, s_front, hit, collided,
                           lat.abs() > cfg.road_half_width))  # fmt: skip
        return [torch.stack(x, 1) for x in zip(*record)]

    return run


@pytest.mark.parametrize("impl", ["plain", "torchrl"])
def test_env_rollout(benchmark, impl):
    run = {"plain": plain_loop, "torchrl": env_rollout}[impl]()
    benchmark.group = "env: 2000 rollouts x 260 steps"
    benchmark.pedantic(run, rounds=5, warmup_rounds=1)


def test_dataset_generation(benchmark):
    from examples.toy_car.dataset import generate

    benchmark.group = "toy car data"
    benchmark.pedantic(lambda: generate(CFG, 1000, seed=0), rounds=3, warmup_rounds=0)


def test_evaluation_with_the_paper_policy(benchmark):
    """2000 closed-loop rollouts of 13 s with an untrained 4x512 tanh policy (the paper's size)."""
    from examples.toy_car.evaluate import rollout
    from examples.toy_car.train import Policy

    torch.manual_seed(0)
    policy = Policy((512, 512, 512, 512), torch.zeros(2), torch.ones(2)).eval()
    n = 20 if benchmark.disabled else CFG.rollouts
    benchmark.group = "toy car data"
    benchmark.pedantic(lambda: rollout(policy.act, CFG, seed=0, n=n), rounds=1, warmup_rounds=0)
