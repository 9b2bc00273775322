import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from examples.toy_car.config import EnvConfig
from examples.toy_car.env import ToyCarEnv, bicycle_step, free_distance, overlaps
from examples.toy_car.track import Track


def test_specs():
    check_env_specs(ToyCarEnv(batch_size=5))
    check_env_specs(ToyCarEnv(batch_size=1, max_steps=3))


def test_one_step_against_closed_form():
    state = torch.tensor([[1.0, 2.0, 0.3, 1.5]])
    action = torch.tensor([[-2.0, 0.4]])
    dt, L = 0.05, 0.3
    nxt = bicycle_step(state, action, dt, L)[0]
    expected = [1.0 + 1.5 * math.cos(0.3) * dt, 2.0 + 1.5 * math.sin(0.3) * dt, 0.3 + 1.5 * 0.4 / L * dt, 1.5 - 2 * dt]
    assert torch.allclose(nxt, torch.tensor(expected))
    assert bicycle_step(torch.tensor([[0, 0, 0, 0.05]]), torch.tensor([[-3.0, 0.0]]), dt, L)[0, 3] == 0  # v >= 0


def test_the_env_steps_by_the_bicycle_dynamics():
    env = ToyCarEnv(EnvConfig(event_probability=0.0), batch_size=3, max_steps=40, seed=1)
    td = env.reset()
    s0 = td["state"].clone()
    td["action"] = torch.zeros(3, 2)
    td = env.step(td)
    assert torch.allclose(td["next", "state"], bicycle_step(s0, td["action"], 0.05, 0.3))
    # a straight-line rollout: heading 0, no steering, constant speed along the bottom straight
    td = env.reset()
    td["state"] = torch.tensor([[-3.0, -2.9, 0.0, 1.0]]).expand(3, 4).clone()

    def coast(td):
        return td.set("action", torch.zeros(3, 2))

    ro = env.rollout(40, policy=coast, tensordict=td, auto_reset=False)
    xs = ro["next", "state"]
    assert torch.allclose(xs[0, :, 1], torch.full((40,), -2.9))
    assert torch.allclose(xs[0, -1, 0], torch.tensor(-3.0 + 40 * 0.05 * 1.0), atol=1e-5)
    assert ro["next", "truncated"][0, -1, 0] and not ro["next", "terminated"].any()
    assert torch.allclose(ro["next", "lateral"][0, :, 0], torch.full((40,), -0.4), atol=1e-5)


def test_reset_draws_seeded_states_from_the_configured_distribution():
    cfg = EnvConfig()
    a, b = ToyCarEnv(cfg, batch_size=4000, seed=3).reset(), ToyCarEnv(cfg, batch_size=4000, seed=3).reset()
    assert torch.equal(a["state"], b["state"])
    v = a["state"][:, 3]
    assert v.min() >= 1.2 and v.max() <= 1.9
    assert (a["lateral"][:, 0] - cfg.lane_offset).abs().max() <= cfg.lateral_jitter + 1e-5
    assert abs(a["event"].float().mean() - cfg.event_probability) < 0.03


def test_partial_reset_keeps_other_rows():
    env = ToyCarEnv(batch_size=3, seed=0)
    td = env.reset()
    td["action"] = torch.ones(3, 2)
    nxt = env.step(td)["next"].clone()
    nxt["_reset"] = torch.tensor([[True], [False], [False]])
    after = env.reset(nxt)
    assert torch.equal(after["state"][1:], nxt["state"][1:]) and after["step_count"][0] == 0


def test_a_car_that_never_brakes_hits_the_pedestrian_for_good():
    cfg = EnvConfig(event_probability=1.0)
    env = ToyCarEnv(cfg, batch_size=1, max_steps=400, seed=0)
    # drive the outer lane at 2 m/s with a simple lane keeper, never braking
    track = env.track

    def keep_lane(td):
        s, lat = td["progress"], td["lateral"]
        _, _, h, k = track.centerline(s[:, 0])
        err = torch.remainder(td["state"][:, 2] - h + math.pi, 2 * math.pi) - math.pi
        tau = k * 0.3 - 2.0 * err - 1.5 * (lat[:, 0] - cfg.lane_offset)
        a = 2.0 - td["state"][:, 3]
        return td.set("action", torch.stack([a, tau], -1))

    ro = env.rollout(400, policy=keep_lane, break_when_any_done=False)
    vis = ro["next", "ped_visible"][0, :, 0]
    assert vis.any() and vis.sum() == round(cfg.visible_time / cfg.dt)
    hit = ro["next", "collision"][0, :, 0]
    assert hit.any(), "a car that never brakes hits the pedestrian"
    first = int(hit.nonzero()[0])
    assert ro["next", "collided"][0, first:, 0].all()
    assert not ro["next", "offroad"].any()


def test_collision_geometry_matches_hand_computed_distances():
    cfg = EnvConfig()
    ped = (1.0, 0.0)
    front = cfg.wheelbase + cfg.front_overhang  # 0.375 ahead of the rear axle
    state = torch.tensor([[1.0 - front - 0.29, 0.0, 0.0, 1.0], [1.0 - front - 0.31, 0.0, 0.0, 1.0]])
    assert overlaps(state, cfg, ped).tolist() == [True, False]
    assert torch.allclose(free_distance(state, cfg, ped), torch.tensor([0.29, 0.31]) - 1.1 * 0.3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda():
    check_env_specs(ToyCarEnv(batch_size=4, device="cuda"))


def test_track_geometry():
    t = Track(7.0, 2.5)
    assert math.isclose(t.length, 14 + 5 * math.pi)
    s = torch.tensor(
        [0.0, 7.0 + 2.5 * math.pi / 2, 7.0 + 2.5 * math.pi + 3.5, 14 + 2.5 * math.pi * 1.5], dtype=torch.float64
    )
    x, y, h, k = t.centerline(s)
    assert torch.allclose(x, torch.tensor([-3.5, 6.0, 0.0, -6.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(y, torch.tensor([-2.5, 0.0, 2.5, 0.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(h, torch.tensor([0, math.pi / 2, math.pi, 3 * math.pi / 2], dtype=torch.float64))
    assert torch.allclose(k, torch.tensor([0, 0.4, 0, 0.4], dtype=torch.float64))
    g = torch.Generator().manual_seed(0)
    ss = torch.rand(500, generator=g, dtype=torch.float64) * t.length
    lat = torch.rand(500, generator=g, dtype=torch.float64) * 1.6 - 0.8
    ps, pl = t.project(*t.point(ss, lat))
    dist = torch.remainder(ps - ss + t.length / 2, t.length) - t.length / 2
    assert dist.abs().max() < 1e-9 and (pl - lat).abs().max() < 1e-9
