import json

import pytest
import torch

from examples.toy_car.config import preset
from examples.toy_car.dataset import load_or_generate, replay_buffer
from examples.toy_car.env import ToyCarEnv
from examples.toy_car.evaluate import metrics, required_deceleration, rollout, wilson
from examples.toy_car.expert import Expert

QUICK = preset("quick")


@pytest.mark.parametrize("seed", [0, 1])
def test_the_expert_reproduces_the_paper_s_conflict(seed):
    ro = rollout(Expert(QUICK.expert, QUICK.env, seed=seed + 1), QUICK, seed)  # 2000 rollouts of 13 s
    m = metrics(ro, QUICK)
    assert 0.15 <= m["collision_rate"] <= 0.21  # the paper's 18% +- 3%
    req = required_deceleration(ro)
    assert req.numel() == m["events"]
    assert (req > QUICK.constraints.a_max).any() and (req < QUICK.constraints.a_max).any()
    assert m["offroad_rate"] == 0.0


def test_expert_brakes_with_zero_steering_while_visible():
    cfg = preset("tiny")
    env = ToyCarEnv(cfg.env, batch_size=200, max_steps=240, seed=0)
    ro = env.rollout(240, policy=Expert(cfg.expert, cfg.env, seed=1), break_when_any_done=False)
    vis = ro["ped_visible"][..., 0]
    a, tau, v = ro["action"][..., 0][vis], ro["action"][..., 1][vis], ro["state"][..., 3][vis]
    assert vis.any() and (tau == 0).all()
    moving = v >= cfg.expert.stop_speed
    assert ((a[moving] >= -3.0) & (a[moving] <= -2.0)).all()


def test_load_or_generate_gives_the_same_dataset_from_cache_or_seed(tmp_path):
    cfg = preset("tiny")
    root = tmp_path / "ds"
    td = load_or_generate(cfg, root, 6, seed=3)
    steps = round(cfg.demo_time / cfg.env.dt)
    assert td.shape == (6 * steps,) and int(td["is_init"].sum()) == 6
    assert ("next", "observation") in td.keys(include_nested=True)
    meta = json.loads((root / "dataset.json").read_text())
    assert meta["parameters"]["seed"] == 3 and "torchrl" in meta["versions"]
    again = load_or_generate(cfg, root, 6, seed=3, log=lambda m: pytest.fail(f"cache not used: {m}"))
    assert torch.equal(again["action"], td["action"])
    fresh = load_or_generate(cfg, tmp_path / "other", 6, seed=3)
    assert torch.equal(fresh["state"], td["state"])  # deterministic from the seed
    rb = replay_buffer(td, 10)
    s = rb.sample()
    assert torch.equal(s["action"], td["action"][s["index"]])


def test_corrupt_or_mismatched_cache_is_regenerated(tmp_path):
    cfg = preset("tiny")
    root = tmp_path / "ds"
    expected = load_or_generate(cfg, root, 4, seed=0)["action"].clone()
    victim = next(p for p in (root / "data").rglob("action.memmap"))
    victim.write_bytes(victim.read_bytes()[:-8])  # truncated
    msgs = []
    again = load_or_generate(cfg, root, 4, seed=0, log=msgs.append)
    assert msgs and "corrupt" in msgs[0] and torch.equal(again["action"], expected)
    victim = next(p for p in (root / "data").rglob("state.memmap"))
    raw = bytearray(victim.read_bytes())
    raw[0] ^= 0xFF  # same size, different bytes
    victim.write_bytes(bytes(raw))
    msgs.clear()
    load_or_generate(cfg, root, 4, seed=0, log=msgs.append)
    assert msgs and "checksums" in msgs[0]
    msgs.clear()
    load_or_generate(cfg, root, 4, seed=1, log=msgs.append)
    assert msgs and "other parameters" in msgs[0]


def test_wilson_interval():
    lo, hi = wilson(18, 100)
    assert abs(lo - 0.1175) < 1e-3 and abs(hi - 0.2658) < 1e-3  # textbook values
    assert wilson(0, 2000)[0] < 1e-12 and wilson(0, 2000)[1] < 0.002
