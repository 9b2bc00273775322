"""The lane-keeping diagnostic (examples/toy_car/lanes.py) and the training option it motivates, ``acc_rows``."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

import examples.toy_car.train as train_module
from examples.toy_car.__main__ import override
from examples.toy_car.config import preset
from examples.toy_car.dataset import load_or_generate
from examples.toy_car.evaluate import metrics, rollout
from examples.toy_car.expert import Expert
from examples.toy_car.lanes import SEGMENTS, expert_steer, gains
from examples.toy_car.lanes import main as lanes
from examples.toy_car.train import Data, ResumeError, train

TINY = preset("tiny")


def with_train(cfg, **changes):
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return Data.build(load_or_generate(TINY, tmp_path_factory.mktemp("ds") / "ds", TINY.demos, seed=0))


def test_acc_rows_takes_only_its_choices():
    with pytest.raises(ValueError, match="acc_rows must be one of"):
        dataclasses.replace(TINY.train, acc_rows="visible")
    with pytest.raises(SystemExit, match="acc_rows must be one of"):
        override(TINY.train, ["acc_rows=none"])
    assert override(TINY.train, ["acc_rows=not_visible"]).acc_rows == "not_visible"
    assert TINY.train.acc_rows == "all"  # the paper's problem by default


@pytest.mark.parametrize("method", ["hierarchical", "flat"])
def test_not_visible_gives_block_a_no_visible_row(data, monkeypatch, method):
    """Every residual of A (the steps' and the outer updates') is taken on rows whose observation shows no
    pedestrian, and A has a row for each of them; with "all" A sees the visible rows too."""
    seen = {}
    original = train_module.a_residual

    def recording(pred, batch, cfg):
        seen.setdefault(cfg.train.acc_rows, []).append(batch.get("observation")[..., 6].clone())  # one-hot "visible"
        return original(pred, batch, cfg)

    monkeypatch.setattr(train_module, "a_residual", recording)
    _, alm, _ = train(method, data, with_train(TINY, acc_rows="not_visible"), seed=0, progress=False)
    _, alm_all, _ = train(method, data, TINY, seed=0, progress=False)
    visible = data.td.get("ped_visible").squeeze(-1)
    assert alm.multipliers("total_acc").shape == (int((~visible).sum()),)
    assert alm_all.multipliers("total_acc").shape == (data.n,)
    assert torch.cat(seen["not_visible"]).eq(0).all()
    assert torch.cat(seen["all"]).eq(1).any()


def test_acc_rows_is_part_of_the_checkpoints_run(tmp_path, data):
    ckpt = tmp_path / "ckpt.pt"
    train("hierarchical", data, with_train(TINY, acc_rows="not_visible"), seed=0, ckpt=ckpt, progress=False)
    assert torch.load(ckpt, weights_only=True)["run"]["train"]["acc_rows"] == "not_visible"
    with pytest.raises(ResumeError, match="acc_rows"):
        train("hierarchical", data, TINY, seed=0, ckpt=ckpt, resume=True, progress=False)
    # a checkpoint written before the field existed trained on every row: it resumes as "all"
    train("hierarchical", data, with_train(TINY, outer=1), seed=0, ckpt=ckpt, progress=False)
    state = torch.load(ckpt, weights_only=True)
    del state["run"]["train"]["acc_rows"]
    torch.save(state, ckpt)
    _, alm, _ = train("hierarchical", data, TINY, seed=0, ckpt=ckpt, resume=True, progress=False)
    assert alm.outer_iteration == TINY.train.outer


def test_gains_of_pure_pursuit_are_its_analytic_ones():
    """On a straight, pure pursuit steers tau = 2 L sin(alpha) / l_d toward the lane point l_d ahead: at the lane,
    d tau / d lateral = -2 L / l_d^2 and d tau / d heading = -2 L / l_d."""
    env, ec = TINY.env, TINY.expert
    steer = expert_steer(Expert(ec, env))
    want = (-2 * env.wheelbase / ec.lookahead**2, -2 * env.wheelbase / ec.lookahead)  # -0.9375, -0.75
    for segment in ("bottom", "top"):
        assert gains(steer, env, segment, lateral_span=0.01, heading_span=0.01) == pytest.approx(want, rel=2e-3)
        assert gains(steer, env, segment) == pytest.approx(want, abs=0.05)  # the default spans: nearly linear
    curve = gains(steer, env, "right")
    assert -0.9 < curve[0] < -0.3 and -0.9 < curve[1] < -0.3  # feedback on the turns too


def test_cli_on_a_tiny_run(tmp_path, data, capsys):
    """A run directory as ``python -m examples.toy_car --preset tiny`` leaves it (without the figures)."""
    methods = {}
    for method in ("hierarchical", "flat"):
        policy, _, _ = train(method, data, TINY, seed=0, ckpt=tmp_path / f"ckpt-{method}-seed0.pt", progress=False)
        methods[method] = metrics(rollout(policy.eval().act, TINY, 20_000), TINY)
    (tmp_path / "results.json").write_text(json.dumps({"preset": "tiny", "seed": 0, "methods": methods}))
    figures = lanes([str(tmp_path), "--horizons", "6", "12"])[str(tmp_path)]
    out = capsys.readouterr().out
    assert "| method | bottom | right | top | left | off road 6 s | off road 12 s |" in out
    assert list(figures) == ["pure pursuit (expert)", "hierarchical", "flat"]
    for name in methods:  # the 12 s rate is the evaluation's (eval_time 12 s), from a rollout of its own
        rates = figures[name][2 * len(SEGMENTS) :]
        assert rates[0] <= rates[1] == pytest.approx(methods[name]["offroad_rate"])
