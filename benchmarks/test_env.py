"""The toy-car env: 2000 batched rollouts of 260 steps with a trivial policy, against a plain torch loop of the
same dynamics (bicycle step, pedestrian trigger and visibility, collision and off-road flags) that records the
same per-step outputs an evaluation reads; dataset generation; the 2000-rollout evaluation with a 4x512 policy."""

import pytest
import torch

from examples.toy_car.config import preset
from examples.toy_car.env import ToyCarEnv, bicycle_step, free_distance, front_midpoint, heading, overlaps
from examples.toy_car.evaluate import EVAL_KEYS

CFG = preset("quick")
B, STEPS = 2000, 260


def env_rollout(b=B, steps=STEPS, actions=None):
    """What ``evaluate.rollout`` does: a lazy rollout, then the keys an evaluation reads stacked over time.

    The policy is zero, or replays ``actions [b, steps, 2]`` open loop."""
    env = ToyCarEnv(CFG.env, batch_size=b, max_steps=steps, seed=0)

    def policy(td):
        t = int(td.get("step_count")[0, 0])
        return td.set("action", torch.zeros(b, 2) if actions is None else actions[:, t])

    def run():
        with torch.no_grad():
            ro = env.rollout(steps, policy=policy, break_when_any_done=False, return_contiguous=False)
        return ro.select(*EVAL_KEYS).contiguous()

    return run


def plain_loop(b=B, steps=STEPS, actions=None):
    """The same transitions written as a bare loop over tensors, recording ``EVAL_KEYS``, stacked at the end."""
    env = ToyCarEnv(CFG.env, batch_size=b, max_steps=steps, seed=0)
    cfg, track, ped = env.cfg, env.track, env.ped
    first, lim = env.reset(), env._action_limit

    def run():
        state, d, left = first["state"], first["d_ped"][:, 0], first["ped_steps_left"][:, 0]
        event, appeared, collided = first["event"][:, 0], first["appeared"][:, 0], first["collided"][:, 0]
        record = []
        for t in range(steps):
            action = torch.zeros(b, 2) if actions is None else actions[:, t].clamp(-lim, lim)
            visible = left > 0
            nxt = bicycle_step(state, action, cfg.dt, cfg.wheelbase)
            cs = heading(nxt)
            front = front_midpoint(nxt, cfg, cs)
            s_front, _ = track.project(*front)
            gap = torch.remainder(env.ped_progress - s_front, track.length)
            start = event & ~appeared & (gap <= cfg.trigger_distance)
            left = torch.where(start, env.visible_steps, (left - 1).clamp(min=0))
            appeared = appeared | start
            _, lat = track.project(nxt[:, 0], nxt[:, 1])
            collided = collided | ((left > 0) & overlaps(nxt, cfg, ped, cs))
            record.append((action, state, d, visible, collided, appeared, lat.abs() > cfg.road_half_width))
            state, d = nxt, free_distance(nxt, cfg, ped, front)
        return [torch.stack(x, 1) for x in zip(*record)]

    return run


def test_plain_loop_is_the_env():
    """The baseline is honest: replaying an expert's actions, it computes what the env's rollout returns, bit for
    bit (pedestrians appear and some cars hit them, so every branch is exercised)."""
    from examples.toy_car.evaluate import rollout
    from examples.toy_car.expert import Expert

    actions = rollout(Expert(CFG.expert, CFG.env, seed=1), CFG, seed=0, n=300).get("action")
    steps = actions.shape[1]
    ro, plain = env_rollout(300, steps, actions)(), plain_loop(300, steps, actions)()
    for key, value in zip(EVAL_KEYS, plain):
        assert torch.equal(ro.get(key).reshape(value.shape), value), key
    assert plain[4][:, -1].any() and plain[5][:, -1].any()  # collisions and pedestrian events happened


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
