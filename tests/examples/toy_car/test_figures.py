"""The toy car's figures as matplotlib objects (Agg): every figure says its run (preset and seed), Fig. 1 has a legend
entry for the expert bundle and arrows in the direction of travel, Fig. 4's outer-iteration axis has integer ticks.
Each test failed before its fix."""

from __future__ import annotations

import pytest
import torch

from examples.toy_car import figures
from examples.toy_car.config import preset
from examples.toy_car.dataset import load_or_generate
from examples.toy_car.evaluate import rollout
from examples.toy_car.expert import Expert

TINY = preset("tiny")
CAPTION = figures.run_caption("tiny", 3)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A tiny dataset and the expert's rollouts (standing in for every method's: the figures only draw them)."""
    torch.set_num_threads(1)
    demos = load_or_generate(TINY, tmp_path_factory.mktemp("ds") / "ds", TINY.demos, seed=0)
    expert = rollout(Expert(TINY.expert, TINY.env, seed=1), TINY, seed=7)
    return demos, {"expert": expert, "hierarchical": expert, "acc_only": expert, "flat": expert}


def history(outer: int) -> list[dict]:
    """``outer`` rows of a hierarchical run's report scalars, as ``train`` returns them."""
    return [{"outer_iteration": i, "level0/pedestrian/penalty": 15.0, "level0/pedestrian/violation_max": 1 / i,
             "level0/pedestrian/multiplier_norm": 10.0 * i, "level1/total_acc/penalty": 5 / i,
             "level1/total_acc/violation_max": 2.0, "level1/total_acc/multiplier_norm": 3.0 * i}
            for i in range(1, outer + 1)]  # fmt: skip


def test_the_run_caption_names_preset_seed_precision():
    assert CAPTION == "preset tiny, seed 3, fp32"
    assert figures.run_caption("quick", 0, "bf16", ["outer=45"]) == "preset quick, seed 0, bf16, --set outer=45"


def test_every_figure_of_a_run_carries_the_run_caption(runs, tmp_path):
    demos, ros = runs
    made = [
        figures.environment(ros["expert"], ros["hierarchical"], demos, TINY, tmp_path / "1.png", caption=CAPTION),
        figures.acceleration_histograms(ros, TINY, tmp_path / "2.png", caption=CAPTION),
        figures.control_histograms(ros, tmp_path / "3.png", caption=CAPTION),
        figures.training_curves({"hierarchical": history(3)}, tmp_path / "4.png", caption=CAPTION),
    ]
    for k, fig in enumerate(made, 1):
        assert fig.get_suptitle() == CAPTION, k
        assert (tmp_path / f"{k}.png").stat().st_size > 10_000


def test_fig1_shows_the_direction_the_car_drives(runs, tmp_path):
    demos, ros = runs
    fig = figures.environment(ros["expert"], ros["hierarchical"], demos, TINY, tmp_path / "fig1.png")
    left, right = fig.axes
    labels = {ax: [t.get_text() for t in ax.get_legend().get_texts()] for ax in (left, right)}
    n = TINY.demos  # the tiny preset has fewer than the 200 drawn
    assert f"expert demonstrations ({n} of {n})" in labels[right]
    assert "learned (hierarchical)" in labels[right]
    for ax in (left, right):
        assert figures.TRAVEL in labels[ax] and "pedestrian" in labels[ax]
        arrows = [a for a in ax.texts if getattr(a, "arrow_patch", None) is not None]
        assert len(arrows) == 2  # one per straight, on the centerline
        for a in arrows:
            (x_from, y_from), (x_to, y_to) = a.xyann, a.xy
            assert y_from == pytest.approx(y_to)  # along a straight
            # counter-clockwise: east on the bottom straight (y < 0), west on the top one
            assert (x_to > x_from) == (y_to < 0)
    # and that is the way the car drives: the expert's rollout moves east along the bottom straight
    state = ros["expert"].get("state")[0]
    bottom = (state[:-1, 1] < -TINY.env.radius + TINY.env.road_half_width) & (state[:-1, 0].abs() < 2)
    assert bottom.any() and (state[1:, 0] - state[:-1, 0])[bottom].gt(0).all()


@pytest.mark.parametrize("outer", [2, 3, 15])  # before: ticks at 1.2, 1.4, ... (the tiny preset) and 1.5, 2.5 (3)
def test_fig4_has_integer_ticks_on_the_outer_iteration_axis(tmp_path, outer):
    fig = figures.training_curves({m: history(outer) for m in ("hierarchical", "acc_only", "flat")}, tmp_path / "4.png")
    for ax in fig.axes:
        lo, hi = ax.get_xlim()
        shown = [t for t in ax.get_xticks() if lo <= t <= hi]
        assert len(shown) >= 2 and all(float(t).is_integer() for t in shown), shown


def run(seed, preset_name="quick", precision="fp32"):
    methods = {m: {"collision_rate": 0.1, "collision_ci95": [0.05, 0.15]} for m in ("expert", *figures.LABELS)}
    return {"seed": seed, "preset": preset_name, "train": {"precision": precision}, "methods": methods}


def test_captions_of_several_runs_name_the_runs_they_summarize(tmp_path):
    fig = figures.table_figure([run(s) for s in range(8)], tmp_path / "t.png", "Table I")
    assert fig.get_suptitle() == "preset quick, seeds 0–7, fp32"
    assert figures.runs_caption([run(1, "paper")]) == "preset paper, seed 1, fp32"
    assert figures.runs_caption([run(0, "paper", "bf16"), run(2, "paper")]) == "preset paper, seeds 0, 2, bf16, fp32"
    merged = {**run(1, "paper"), "precision": {"expert": "fp32", "hierarchical": "bf16"}}  # summarize.merge's
    assert figures.runs_caption([merged]) == "preset paper, seed 1, bf16, fp32"
    no_preset = {k: v for k, v in run(4).items() if k not in ("preset", "train")}  # an older results.json
    assert figures.runs_caption([no_preset]) == "preset not recorded, seed 4"
