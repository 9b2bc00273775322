"""Nothing lost, nothing silently wrong: copies, checkpoints of the wrong run, low precision, overflow, bad schedules.

Each test failed on the code before its fix (see the closing note of the reliability issue).
"""

from __future__ import annotations

import copy
import io
import math
import pickle

import pytest
import torch

from lexalm import ConstraintBlock, HierarchicalALM, StagedALM, cones, schedules

F64 = torch.float64


def two_level(dtype=F64, alm_class=HierarchicalALM, **kw):
    """x in R^2; level 0: x0 + x1 >= 2 (1 row), level 1: x <= 0 (2 rows); trained a few outer iterations."""
    x = torch.tensor([1.0, 2.0], dtype=dtype, requires_grad=True)
    blocks = [
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=dtype, reduction="sum"),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=dtype, reduction="sum"),
    ]
    if alm_class is StagedALM:  # one stage per outer iteration, a penalty SGD at lr 0.02 can take
        blocks = [ConstraintBlock(b.name, b.cone, priority=b.priority, shape=b.shape, dtype=dtype) for b in blocks]
        kw = {"penalty": 10.0, "max_stage_iterations": 1, **kw}
    alm = alm_class(torch.optim.SGD([x], lr=0.02), blocks, **kw)
    return x, alm


def residuals(x):
    return {"high": (x[0] + x[1] - 2).reshape(1), "low": x}


def run(x, alm, outer=3, inner=20):
    for _ in range(outer):
        for _ in range(inner):
            alm.zero_grad()
            alm.lagrangian(0.5 * (x - 1).square().sum(), residuals(x)).backward()
            alm.step()
        alm.update_multipliers(residuals(x.detach()))


def same_state(a, b):
    assert a.outer_iteration == b.outer_iteration
    for blk in a.blocks:
        assert torch.equal(a.multipliers(blk.name), b.multipliers(blk.name))
        assert a.penalty(blk.name) == b.penalty(blk.name)
    assert str(a.report()) == str(b.report())


# ---------------------------------------------------------------- 1. copies keep everything
@pytest.mark.parametrize("alm_class", [HierarchicalALM, StagedALM])
@pytest.mark.parametrize("how", ["pickle", "torch.save", "deepcopy", "copy"])
def test_copies_keep_the_multipliers_and_the_counter(alm_class, how):
    x, alm = two_level(alm_class=alm_class)
    run(x, alm)
    kept = alm.shift("low") if alm_class is StagedALM else alm.multipliers("low")
    assert alm.outer_iteration == 3 and kept.abs().sum() > 0  # something to lose
    if how == "pickle":
        other = pickle.loads(pickle.dumps(alm))
    elif how == "torch.save":
        buf = io.BytesIO()
        torch.save({"alm": alm}, buf)
        buf.seek(0)
        other = torch.load(buf, weights_only=False)["alm"]
    elif how == "deepcopy":
        other = copy.deepcopy(alm)
    else:
        other = copy.copy(alm)
    assert type(other) is alm_class
    same_state(alm, other)
    if alm_class is StagedALM:
        assert other.stage == alm.stage and other.stage_ends == alm.stage_ends
        assert torch.equal(other.shift("low"), alm.shift("low"))
    # the copy is a working optimizer: one more outer iteration on its own parameters
    y = other.param_groups[0]["params"][0]
    run(y, other, outer=1)
    assert other.outer_iteration == 4


def test_a_deep_copy_is_independent():
    x, alm = two_level()
    run(x, alm)
    other = copy.deepcopy(alm)
    run(other.param_groups[0]["params"][0], other, outer=2)
    assert alm.outer_iteration == 3 and other.outer_iteration == 5
    assert not torch.equal(alm.multipliers("low"), other.multipliers("low"))


def test_state_dict_hooks_run_as_on_a_torch_optimizer():
    x, alm = two_level()
    run(x, alm, outer=1)
    calls = []
    alm.register_state_dict_pre_hook(lambda opt: calls.append(("pre", opt is alm)))

    def post(opt, sd):
        calls.append(("post", "multipliers" in sd))
        return {**sd, "note": "from a hook"}

    alm.register_state_dict_post_hook(post)
    sd = alm.state_dict()
    assert sd["note"] == "from a hook" and calls == [("pre", True), ("post", True)]

    def load_pre(opt, sd):
        calls.append(("load_pre", sd.get("note")))
        return {k: v for k, v in sd.items() if k != "note"}

    alm.register_load_state_dict_pre_hook(load_pre)
    alm.register_load_state_dict_post_hook(lambda opt: calls.append(("load_post", opt.outer_iteration)))
    alm.load_state_dict(sd)
    assert calls[2:] == [("load_pre", "from a hook"), ("load_post", 1)]


# ---------------------------------------------------------------- 2. chunk orders
@pytest.mark.parametrize("order", ["empty-then-dense", "dense-then-empty"])
def test_a_dense_chunk_beside_an_empty_indexed_one_is_written(order):
    x, alm = two_level()
    dense = torch.tensor([1.0, 2.0], dtype=F64)
    empty = (torch.zeros(0, dtype=F64), torch.zeros(0, dtype=torch.long))
    chunks = [{"low": empty}, {"low": dense, "high": torch.ones(1, dtype=F64)}]
    with alm.outer_update() as u:
        for chunk in chunks if order == "empty-then-dense" else chunks[::-1]:
            u.add(chunk)
    gamma = schedules.default_schedules(2)[1](0)  # 5: the lowest level's first penalty
    assert alm.multipliers("low").tolist() == [-gamma * 1.0, -gamma * 2.0]  # -gamma * max(c, 0)
    assert alm.report().block("low").rows == 2


def test_an_indexed_chunk_after_a_dense_one_is_refused():
    x, alm = two_level()
    with pytest.raises(ValueError, match="already given"), alm.outer_update() as u:
        u.add({"low": torch.ones(2, dtype=F64), "high": torch.ones(1, dtype=F64)})
        u.add({"low": (torch.ones(1, dtype=F64), torch.tensor([1]))})
    assert alm.outer_iteration == 0


# ---------------------------------------------------------------- 3. checkpoints of another problem
def _variant(**changes):
    """The two-level problem's blocks with some changes, as a fresh HierarchicalALM."""
    base = dict(
        high=dict(cone=cones.Nonnegative(), priority=0, shape=(1,), reduction="sum"),
        low=dict(cone=cones.Nonpositive(), priority=1, shape=(2,), reduction="sum"),
    )
    for key, value in changes.items():
        name, field = key.split("__")
        base[name][field] = value
    x = torch.zeros(2, dtype=F64, requires_grad=True)
    blocks = [ConstraintBlock(n, **{**kw, "dtype": F64}) for n, kw in base.items()]
    return HierarchicalALM(torch.optim.SGD([x], lr=0.02), blocks, check_schedules=False)


MISMATCHES = {
    "swapped priorities": (dict(high__priority=1, low__priority=0), "level"),
    "levels merged": (dict(high__priority=0, low__priority=0), "level"),
    "another cone": (dict(low__cone=cones.Nonnegative()), "cone"),
    "another box": (dict(low__cone=cones.Box(-1.0, 0.0)), "cone"),
    "another reduction": (dict(low__reduction="mean"), "reduction"),
    "another schedule": (dict(low__penalty=schedules.Constant(7.0)), "penalty"),
    "another shape": (dict(low__shape=(3,)), "shape"),
}


@pytest.mark.parametrize("case", MISMATCHES, ids=list(MISMATCHES))
def test_a_checkpoint_of_another_problem_is_refused_and_changes_nothing(case):
    x, alm = two_level()
    run(x, alm)
    changes, word = MISMATCHES[case]
    other = _variant(**changes)
    before = other.state_dict()
    with pytest.raises(ValueError, match=word):
        other.load_state_dict(alm.state_dict())
    after = other.state_dict()
    assert after["outer_iteration"] == before["outer_iteration"] == 0
    assert all(torch.equal(after["multipliers"][n], before["multipliers"][n]) for n in before["multipliers"])


def test_tampered_or_edited_checkpoints_are_refused():
    x, alm = two_level()
    run(x, alm)
    good = alm.state_dict()
    wrong_sign = {**good, "multipliers": {**good["multipliers"], "low": torch.tensor([1.0, 0.0], dtype=F64)}}
    with pytest.raises(ValueError, match="-K°"):
        alm.load_state_dict(wrong_sign)
    edited = {**good, "blocks": {**good["blocks"], "low": {**good["blocks"]["low"], "cone": "Nonnegative()"}}}
    with pytest.raises(ValueError, match="'low'"):
        alm.load_state_dict(edited)
    removed = {k: v for k, v in good.items() if k != "blocks"}
    with pytest.raises(ValueError, match="blocks"):
        alm.load_state_dict(removed)
    assert alm.outer_iteration == 3


def test_a_staged_checkpoint_does_not_load_into_a_hierarchical_alm_nor_the_reverse():
    x, staged = two_level(alm_class=StagedALM)
    run(x, staged)
    y, plain = two_level()
    with pytest.raises(ValueError, match="StagedALM"):
        plain.load_state_dict(staged.state_dict())
    z, staged2 = two_level(alm_class=StagedALM)
    with pytest.raises(ValueError, match="HierarchicalALM"):
        staged2.load_state_dict(plain.state_dict())
    assert plain.outer_iteration == staged2.outer_iteration == 0


def test_format_version_1_checkpoints_still_load():
    """``tests/data/format1_two_level.pt``: state dicts that lexalm 0.1.0 wrote (format 1: names, shapes and
    priorities only) after this file's ``run(*two_level(...))``. They load, and a run continued from them equals one
    continued from this version's own state; they are checked as far as they can be (levels, the sign)."""
    from pathlib import Path

    saved = torch.load(Path(__file__).parent / "data" / "format1_two_level.pt", weights_only=True)
    for name, cls in (("hierarchical", HierarchicalALM), ("staged", StagedALM)):
        v1 = saved[name]["alm"]
        assert v1["format_version"] == 1
        x, ours = two_level(alm_class=cls)
        run(x, ours)  # this version's own run to the same point
        y, loaded = two_level(alm_class=cls)
        loaded.load_state_dict(v1)
        with torch.no_grad():
            y.copy_(saved[name]["x"])
        same_state(ours, loaded)
        run(x, ours, outer=1)
        run(y, loaded, outer=1)
        same_state(ours, loaded)
        assert torch.equal(x, y)
    v1 = saved["hierarchical"]["alm"]
    swapped = {**v1, "blocks": {"high": {**v1["blocks"]["high"], "priority": 5}, "low": v1["blocks"]["low"]}}
    with pytest.raises(ValueError, match="level"):
        two_level()[1].load_state_dict(swapped)
    flipped = {**v1, "multipliers": {**v1["multipliers"], "low": -v1["multipliers"]["low"] + 1}}
    with pytest.raises(ValueError, match="-K°"):
        two_level()[1].load_state_dict(flipped)
    with pytest.raises(ValueError, match="StagedALM"):
        two_level()[1].load_state_dict(saved["staged"]["alm"])


# ---------------------------------------------------------------- 5-7. precision and overflow
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_tables_are_refused(dtype):
    with pytest.raises(TypeError, match="float32"):
        ConstraintBlock("a", cones.Zero(), dtype=dtype)


def test_a_penalty_that_overflows_the_table_is_an_error_before_anything_is_written():
    x = torch.zeros(1, requires_grad=True)
    block = ConstraintBlock("a", cones.Nonpositive(), shape=(1,), penalty=schedules.Geometric(1.0, 10.0))
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block], check_schedules=False)
    for _ in range(38):
        alm.update_multipliers({"a": torch.zeros(1)})
    before = alm.multipliers("a"), alm.outer_iteration
    for _ in range(2):  # a retry must not write or advance either
        with pytest.raises(ValueError, match=r"block 'a'.*1e\+39.*i=39.*float32"):
            alm.update_multipliers({"a": torch.ones(1)})
        assert alm.outer_iteration == before[1] == 38 and torch.equal(alm.multipliers("a"), before[0])
    with pytest.raises(ValueError, match=r"block 'b'.*float32"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("b", cones.Zero(), penalty=1e39)])


def test_multipliers_that_overflow_are_an_error_before_anything_is_written():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive(), shape=(1,),
                          penalty=1e30, reduction="sum")])  # fmt: skip
    with pytest.raises(ValueError, match=r"block 'a'.*overflow.*float32"):
        alm.update_multipliers({"a": torch.tensor([1e10])})  # -1e30 * 1e10: beyond float32
    assert alm.outer_iteration == 0 and float(alm.multipliers("a")) == 0.0


def test_a_float64_residual_of_a_float32_block_is_not_overflowed():
    """1e39 is finite in float64 but not in float32: the Lagrangian is computed in float64 (finite, not NaN), and an
    update whose multipliers would overflow the float32 table says so instead of 'NaN or Inf'."""
    x = torch.tensor([1e39], dtype=F64, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive(), shape=(1,))])
    value = alm.lagrangian(torch.tensor(0.0), {"a": x})
    assert value.dtype == F64 and math.isfinite(float(value))
    value.backward()
    assert torch.isfinite(x.grad).all()
    with pytest.raises(ValueError, match=r"block 'a'.*overflow.*float32"):
        alm.update_multipliers({"a": x.detach()})
    # a float64 residual that fits is computed in float64 and stored in float32
    alm.update_multipliers({"a": torch.tensor([0.1], dtype=F64)})
    assert alm.multipliers("a").dtype == torch.float32
    assert float(alm.multipliers("a")) == pytest.approx(-15 * 0.1)


# ---------------------------------------------------------------- 11. schedules
def test_a_schedule_must_return_a_number_and_its_errors_name_the_block():
    x = torch.zeros(1, requires_grad=True)
    with pytest.raises(ValueError, match=r"block 'a'.*'15'.*i=0"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), penalty=lambda i: "15")],
                        check_schedules=False)  # fmt: skip

    def broken(i):
        if i >= 1:
            raise KeyError("no such table")
        return 1.0

    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), shape=(1,),
                          penalty=broken)], check_schedules=False)  # fmt: skip
    with pytest.raises(ValueError, match=r"block 'a'.*i=1.*KeyError.*no such table"):
        alm.update_multipliers({"a": torch.ones(1)})
    assert alm.outer_iteration == 0
