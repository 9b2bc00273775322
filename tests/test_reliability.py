"""Nothing lost, nothing silently wrong: copies, checkpoints of the wrong run, low precision, overflow, bad schedules.

Each test failed on the code before its fix (see the closing note of the reliability issue).
"""

from __future__ import annotations

import copy
import io
import math
import pickle
import warnings

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, ScheduleWarning, StagedALM, cones, schedules

F64 = torch.float64


def two_level(dtype=F64, alm_class=HierarchicalALM, **kw):
    """x in R^2; level 0: x0 + x1 >= 2 (1 row), level 1: x <= 0 (2 rows); trained a few outer iterations."""
    x = torch.tensor([1.0, 2.0], dtype=dtype, requires_grad=True)
    blocks = [  # the penalties lexalm 0.1.0 gave by default (the format-1 file was written with them)
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=dtype, reduction="sum",
                        penalty=schedules.Constant(15.0)),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=dtype, reduction="sum",
                        penalty=schedules.Harmonic(5.0)),
    ]  # fmt: skip
    if alm_class is StagedALM:  # one stage per outer iteration, a penalty SGD at lr 0.02 can take
        blocks = [ConstraintBlock(b.name, b.cone, priority=b.priority, shape=b.shape, dtype=dtype) for b in blocks]
        kw = {"penalty": 10.0, "max_stage_iterations": 1, **kw}
    kw = {"method": IALM(), **kw} if alm_class is HierarchicalALM else kw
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


def same_state(a, b, statuses=True):
    assert a.outer_iteration == b.outer_iteration
    for blk in a.blocks:
        assert torch.equal(a.multipliers(blk.name), b.multipliers(blk.name))
        assert a.penalty(blk.name) == b.penalty(blk.name)
    if statuses:
        assert str(a.report()) == str(b.report())
    else:
        da, db = a.report().to_dict(), b.report().to_dict()
        assert da.keys() == db.keys()
        for key in (k for k in da if k.count("/") == 2):  # the blocks' figures, not the levels' statuses
            assert da[key] == pytest.approx(db[key], rel=1e-12), key


# ---------------------------------------------------------------- 1. copies keep everything
@pytest.mark.parametrize("alm_class", [HierarchicalALM, StagedALM])
@pytest.mark.parametrize("how", ["pickle", "torch.save", "deepcopy", "copy"])
def test_a_copy_is_a_working_alm_with_the_same_state(alm_class, how):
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
    _x, alm = two_level()
    dense = torch.tensor([1.0, 2.0], dtype=F64)
    empty = (torch.zeros(0, dtype=F64), torch.zeros(0, dtype=torch.long))
    chunks = [{"low": empty}, {"low": dense, "high": torch.ones(1, dtype=F64)}]
    with alm.outer_update() as u:
        for chunk in chunks if order == "empty-then-dense" else chunks[::-1]:
            u.add(chunk)
    gamma = 5.0  # the low block's first penalty
    assert alm.multipliers("low").tolist() == [-gamma * 1.0, -gamma * 2.0]  # -gamma * max(c, 0)
    assert alm.report().block("low").rows == 2


def test_an_indexed_chunk_after_a_dense_one_is_refused():
    _x, alm = two_level()
    with pytest.raises(ValueError, match="already given"), alm.outer_update() as u:
        u.add({"low": torch.ones(2, dtype=F64), "high": torch.ones(1, dtype=F64)})
        u.add({"low": (torch.ones(1, dtype=F64), torch.tensor([1]))})
    assert alm.outer_iteration == 0


# ---------------------------------------------------------------- 3. checkpoints of another problem
def _variant(**changes):
    """The two-level problem's blocks with some changes, as a fresh HierarchicalALM."""
    base = dict(
        high=dict(cone=cones.Nonnegative(), priority=0, shape=(1,), reduction="sum", penalty=schedules.Constant(15.0)),
        low=dict(cone=cones.Nonpositive(), priority=1, shape=(2,), reduction="sum", penalty=schedules.Harmonic(5.0)),
    )
    for key, value in changes.items():
        name, field = key.split("__")
        base[name][field] = value
    x = torch.zeros(2, dtype=F64, requires_grad=True)
    blocks = [ConstraintBlock(n, **{**kw, "dtype": F64}) for n, kw in base.items()]
    return HierarchicalALM(torch.optim.SGD([x], lr=0.02), blocks, check_schedules=False, method=IALM())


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
def test_a_checkpoint_of_another_problem_is_refused_before_any_write(case):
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
    _y, plain = two_level()
    with pytest.raises(ValueError, match="StagedALM"):
        plain.load_state_dict(staged.state_dict())
    _z, staged2 = two_level(alm_class=StagedALM)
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
        same_state(ours, loaded, statuses=False)  # format 1 has no status history: the rule starts over
        run(x, ours, outer=1)
        run(y, loaded, outer=1)
        same_state(ours, loaded, statuses=False)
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
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block], check_schedules=False, method=IALM())
    for _ in range(38):
        alm.update_multipliers({"a": torch.zeros(1)})
    before = alm.multipliers("a"), alm.outer_iteration
    for _ in range(2):  # a retry must not write or advance either
        with pytest.raises(ValueError, match=r"block 'a'.*1e\+39.*i=39.*float32"):
            alm.update_multipliers({"a": torch.ones(1)})
        assert alm.outer_iteration == before[1] == 38 and torch.equal(alm.multipliers("a"), before[0])
    with pytest.raises(ValueError, match=r"block 'b'.*float32"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("b", cones.Zero(), penalty=1e39)], method=IALM())


def test_multipliers_that_overflow_are_an_error_before_anything_is_written():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive(), shape=(1,),
                          penalty=1e30, reduction="sum")], method=IALM())  # fmt: skip
    with pytest.raises(ValueError, match=r"block 'a'.*overflow.*float32"):
        alm.update_multipliers({"a": torch.tensor([1e10])})  # -1e30 * 1e10: beyond float32
    assert alm.outer_iteration == 0 and float(alm.multipliers("a")) == 0.0


def test_a_float64_residual_of_a_float32_block_is_not_overflowed():
    """1e39 is finite in float64 but not in float32: the Lagrangian is computed in float64 (finite, not NaN), and an
    update whose multipliers would overflow the float32 table says so instead of 'NaN or Inf'."""
    x = torch.tensor([1e39], dtype=F64, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive(), shape=(1,))], method=IALM()
    )
    value = alm.lagrangian(torch.tensor(0.0), {"a": x})
    assert value.dtype == F64 and math.isfinite(float(value.detach()))
    value.backward()
    assert torch.isfinite(x.grad).all()
    with pytest.raises(ValueError, match=r"block 'a'.*overflow.*float32"):
        alm.update_multipliers({"a": x.detach()})
    # a float64 residual that fits is computed in float64 and stored in float32
    alm.update_multipliers({"a": torch.tensor([0.1], dtype=F64)})
    assert alm.multipliers("a").dtype == torch.float32
    assert float(alm.multipliers("a")) == pytest.approx(-15 * 0.1)


# ---------------------------------------------------------------- 11. schedules
def test_a_bad_schedule_s_error_names_the_block():
    x = torch.zeros(1, requires_grad=True)
    with pytest.raises(ValueError, match=r"block 'a'.*'15'.*i=0"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), penalty=lambda i: "15")],
                        check_schedules=False, method=IALM())  # fmt: skip

    def broken(i):
        if i >= 1:
            raise KeyError("no such table")
        return 1.0

    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), shape=(1,),
                          penalty=broken)], check_schedules=False, method=IALM())  # fmt: skip
    with pytest.raises(ValueError, match=r"block 'a'.*i=1.*KeyError.*no such table"):
        alm.update_multipliers({"a": torch.ones(1)})
    assert alm.outer_iteration == 0


# ---------------------------------------------------------------- found by a red team after the fixes above
def test_a_copy_of_an_alm_with_a_scheduler_steps_its_own_parameters():
    x = torch.ones(2, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive(), shape=(2,))], method=IALM()
    )
    torch.optim.lr_scheduler.StepLR(alm, 10)  # patches alm.step with a wrapper that refers to alm
    other = copy.deepcopy(alm)
    y = other.param_groups[0]["params"][0]
    x.grad, y.grad = torch.ones(2), torch.ones(2)
    other.step()
    assert torch.equal(x.detach(), torch.ones(2)) and torch.allclose(y.detach(), torch.full((2,), 0.9))
    assert pickle.loads(pickle.dumps(alm)).outer_iteration == 0


def test_a_shallow_copy_shares_the_parameters_but_not_the_multipliers():
    x, alm = two_level()
    run(x, alm, outer=1)
    before = alm.state_dict()
    other = copy.copy(alm)
    assert other.optimizer is alm.optimizer
    run(x, other, outer=2)
    assert alm.outer_iteration == 1 and other.outer_iteration == 3
    assert all(torch.equal(alm.multipliers(n), before["multipliers"][n]) for n in ("high", "low"))
    assert alm.penalty("low") == before["blocks"]["low"]["penalty"]


def test_staged_alm_keeps_a_copy_of_what_it_keeps():
    """A Zero-cone residual passed as a view of the parameters (x.detach()) must not alias the stage's estimate:
    the stage would then see no change and end at once on an unconverged shift."""

    def stages(alias):
        x = torch.tensor([3.0, -2.0], requires_grad=True)
        alm = StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("hi", cones.Zero(), 0, shape=(2,)),
                        ConstraintBlock("lo", cones.Nonpositive(), 1, shape=(1,))], tol=1e-6)  # fmt: skip
        for _ in range(3):
            for _ in range(5):
                alm.zero_grad()
                alm.lagrangian((x**2).sum(), {"hi": x, "lo": (x[0] - 5).reshape(1)}).backward()
                alm.step()
            v = x.detach() if alias else x.detach().clone()
            alm.update_multipliers({"hi": v, "lo": (v[0] - 5).reshape(1)})
        return alm.stage_ends

    assert stages(alias=True) == stages(alias=False) == []


def test_staged_stages_end_the_same_with_float64_residuals_of_float32_blocks():
    def ends(dtype):
        x = torch.zeros(1, requires_grad=True)
        x.grad = torch.zeros(1)  # a stationary inner solve
        s = StagedALM(torch.optim.SGD([x], lr=0.1), [
            ConstraintBlock("h", cones.Nonpositive(), 0, shape=(1,)), ConstraintBlock("l", cones.Nonpositive(), 1,
            shape=(1,))])  # fmt: skip
        for _ in range(20):
            s.update_multipliers({"h": torch.tensor([1.1], dtype=dtype), "l": torch.tensor([0.3], dtype=dtype)})
        return s.stage_ends

    assert ends(torch.float64) == ends(torch.float32) == [2, 4]


def test_a_chunk_that_overflows_stages_none_of_its_blocks():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("a", cones.Nonpositive(), shape=(4,), penalty=1.0, reduction="sum"),
        ConstraintBlock("b", cones.Nonpositive(), shape=(2,), penalty=1e30, reduction="sum")],
            method=IALM())  # fmt: skip
    with alm.outer_update() as u:
        u.add({"a": (torch.tensor([1.0, 1.0]), torch.tensor([0, 1])), "b": (torch.tensor([0.0]), torch.tensor([0]))})
        with pytest.raises(ValueError, match="overflow"):
            u.add(
                {"a": (torch.tensor([7.0, 7.0]), torch.tensor([2, 3])), "b": (torch.tensor([1e10]), torch.tensor([1]))}
            )
        u.add({"a": (torch.tensor([2.0, 2.0]), torch.tensor([2, 3])), "b": (torch.tensor([0.0]), torch.tensor([1]))})
    assert alm.multipliers("a").tolist() == [-1.0, -1.0, -2.0, -2.0]


def test_an_outer_update_left_open_across_another_update_or_a_load_is_refused():
    x, alm = two_level()
    run(x, alm, outer=1)
    saved = alm.state_dict()
    r = residuals(x.detach())
    with pytest.raises(RuntimeError, match="changed since this outer update began"), alm.outer_update() as u:
        u.add(r)
        alm.update_multipliers(r)  # another update commits first
    assert alm.outer_iteration == 2
    with pytest.raises(RuntimeError, match="changed"), alm.outer_update() as u:
        u.add(r)
        alm.load_state_dict(saved)
    assert alm.outer_iteration == 1
    with alm.outer_update() as u:  # calling commit() inside the block commits once
        u.add(r)
        u.commit()
    assert alm.outer_iteration == 2
    u = alm.outer_update()  # prepared (checked), then another update commits before its writes run
    u.add(r)
    prepared = u.prepare()
    before = alm.multipliers("low").clone()
    alm.update_multipliers(residuals(x.detach() + 1))
    after = alm.multipliers("low").clone()
    with pytest.raises(RuntimeError, match="changed since this outer update began"):
        prepared.apply()
    assert alm.outer_iteration == 3 and torch.equal(alm.multipliers("low"), after) and not torch.equal(after, before)
    u = alm.outer_update()  # and writes run once
    u.add(r)
    prepared = u.prepare()
    prepared.apply()
    with pytest.raises(RuntimeError, match="changed"):
        prepared.apply()
    assert alm.outer_iteration == 4


def test_malformed_stage_ends_are_refused_before_anything_is_written():
    x, staged = two_level(alm_class=StagedALM)
    run(x, staged)
    good = staged.state_dict()
    _y, fresh = two_level(alm_class=StagedALM)
    for ends in (["x"], [None], [99, 100], [2.7, 3], [2, 1], [0, 2]):
        bad = {**good, "method_state": {**good["method_state"], "ends": ends}}
        with pytest.raises(ValueError, match=r"method_state\.ends"):
            fresh.load_state_dict(bad)
        assert fresh.outer_iteration == 0 and fresh.stage == 0


def test_a_custom_set_s_parameters_are_compared_whatever_their_type():
    class Ball(cones.ConvexSet):
        event_ndim = 1

        def __init__(self, center, radius):
            self.center, self.radius = tuple(center), radius

        def project(self, z):
            c = torch.tensor(self.center, dtype=z.dtype)
            d = z - c
            n = d.norm(dim=-1, keepdim=True).clamp_min(self.radius)
            return c + d * (self.radius / n)

    def make(center):
        x = torch.zeros(2, requires_grad=True)
        return HierarchicalALM(
            torch.optim.SGD([x], lr=0.1), [ConstraintBlock("b", Ball(center, 1.0), shape=(2,))], method=IALM()
        )

    a = make((0.0, 0.0))
    a.update_multipliers({"b": torch.tensor([3.0, 0.0])})
    with pytest.raises(ValueError, match="cone"):
        make((5.0, 5.0)).load_state_dict(a.state_dict())
    make((0.0, 0.0)).load_state_dict(a.state_dict())


def test_integer_schedules_that_outgrow_floats_name_the_block():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), shape=(1,),
                          penalty=lambda i: 2**i)], check_schedules=False, method=IALM())  # fmt: skip
    with pytest.raises(ValueError, match=r"block 'a'.*i=1024"):  # a load checks the penalty at its iteration
        alm.load_state_dict({**alm.state_dict(), "outer_iteration": 1024})
    with pytest.warns(schedules.ScheduleWarning, match="'a'"):
        HierarchicalALM(
            torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), penalty=lambda i: 2**i)], method=IALM()
        )


def test_a_failed_move_changes_nothing():
    x, alm = two_level()
    with pytest.raises((RuntimeError, AssertionError, ValueError)):
        alm.to("cuda:99" if torch.cuda.is_available() else "cuda")
    run(x, alm, outer=1)  # still works on its own device
    assert alm.multipliers("low").device.type == "cpu"


def test_malformed_checkpoint_entries_are_refused_before_any_write():
    x, alm = two_level()
    run(x, alm)
    good = alm.state_dict()
    fig = good["last_update"]["low"]
    bad = [
        {**good, "last_update": {**good["last_update"], "low": {**fig, "figures": torch.full((4,), math.nan)}}},
        {**good, "last_update": {**good["last_update"], "low": {**fig, "rows": -3}}},
        {**good, "last_update": {**good["last_update"], "low": {**fig, "rows": 999}}},
        {**good, "last_update": {**good["last_update"], "low": {**fig, "rows": True}}},
        {**good, "last_update": "nope"},
        {**good, "multipliers": {**good["multipliers"], "low": None}},
        {**good, "multipliers": {**good["multipliers"], "low": torch.zeros(2, dtype=torch.complex64)}},
        {**good, "multipliers": {**good["multipliers"], "low": torch.zeros(2, device="meta")}},
        {**good, "multipliers": [good["multipliers"]["low"]]},
        {**good, "optimizer": None},
    ]
    _y, fresh = two_level()
    for state in bad:
        with pytest.raises(ValueError):
            fresh.load_state_dict(state)
        assert fresh.outer_iteration == 0 and fresh.multipliers("low").abs().sum() == 0


def test_a_reload_reports_the_same_figures_as_before():
    """Figures of float64 residuals of float32 blocks keep their precision through a checkpoint (they were cast to
    float32 on load, and a shift just under the tolerance could read above it after a resume)."""

    def make():
        return HierarchicalALM(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1),
                               [ConstraintBlock("a", cones.Nonpositive(), shape=(1,), penalty=1.0)],
                                   method=IALM())  # fmt: skip

    alm = make()
    alm.update_multipliers({"a": torch.tensor([0.99999999e-3], dtype=F64)})
    other = make()
    other.load_state_dict(alm.state_dict())
    assert other.report().block("a").shift_max == alm.report().block("a").shift_max == 0.99999999e-3


def test_inputs_are_taken_by_value_in_checked_types():
    import numpy as np

    lower = torch.zeros(2)
    box = cones.Box(lower, 1.0)
    lower.fill_(5.0)
    assert box.project(torch.tensor([0.5, 0.5])).tolist() == [0.5, 0.5]
    x, alm = two_level()
    with pytest.raises(ValueError, match="scalar"):
        alm.lagrangian(torch.zeros(3), residuals(x))
    with pytest.raises(ValueError, match="shape must be a tuple"):
        ConstraintBlock("s", cones.Zero(), shape=3)
    b = ConstraintBlock("n", cones.Zero(), priority=np.int64(2), shape=(np.int64(3),))
    assert b.priority == 2 and b.shape == (3,) and type(b.shape[0]) is int


def test_report_figures_do_not_overflow_float32():
    alm = HierarchicalALM(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1),
                          [ConstraintBlock("a", cones.Nonpositive(), shape=(4,), penalty=1e-12)],
                              method=IALM())  # fmt: skip
    alm.update_multipliers({"a": torch.full((4,), 2e19)})
    assert alm.report().block("a").violation_norm == pytest.approx(4e19, rel=1e-5)


def test_a_load_whose_warning_is_an_error_writes_nothing():
    """Given penalties that invert the levels warn at the first settling. Under warnings-as-errors a load into a
    fresh ALM raised after the base optimizer's state was loaded (the tables empty, the counter 0); the warning
    now comes before any write."""

    def make():
        x = torch.zeros(1, requires_grad=True)
        return x, HierarchicalALM(torch.optim.Adam([x], lr=0.1), [
            ConstraintBlock("cap", cones.Nonpositive(), priority=0, penalty=15.0),
            ConstraintBlock("floor", cones.Nonnegative(), priority=1, penalty=schedules.Harmonic(5.0))],
                method=IALM())  # fmt: skip

    def res(x):
        return {"cap": x.expand(201) - 1, "floor": x.reshape(1) - 2}

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x, alm = make()
        alm.zero_grad()
        alm.lagrangian(x.sum(), res(x)).backward()
        alm.step()
        alm.update_multipliers(res(x.detach()))
        state = alm.state_dict()
    _, fresh = make()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ScheduleWarning):
            fresh.load_state_dict(state)
    assert fresh.optimizer.state_dict()["state"] == {} and fresh.outer_iteration == 0
    with pytest.raises(RuntimeError, match="shape is not known yet"):
        fresh.multipliers("cap")
    with pytest.warns(ScheduleWarning):
        fresh.load_state_dict(state)
    assert fresh.outer_iteration == 1


# ---------------------------------------------------------------- found by a third red team
def test_a_chunk_s_index_buffer_refilled_for_the_next_chunk_moves_no_rows():
    """An index tensor the caller refills between chunks: the rows are those of the add (the index was kept by
    reference, so the first chunk's multipliers went to the second chunk's rows, and a refill of the same block's
    buffer read as 'row 2 was already given')."""
    x = torch.zeros(1, requires_grad=True)
    make = [ConstraintBlock(n, cones.Nonpositive(), shape=(4,), reduction="sum", penalty=2.0) for n in "ab"]
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), make, method=IALM())
    r, idx = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([0, 1])
    with alm.outer_update() as u:
        u.add({"a": (r[idx], idx)})
        idx.copy_(torch.tensor([2, 3]))
        u.add({"b": (r[idx], idx)})
    assert alm.multipliers("a").tolist() == [-2.0, -4.0, 0.0, 0.0]  # -gamma * max(c, 0) on the rows given
    assert alm.multipliers("b").tolist() == [0.0, 0.0, -6.0, -8.0]
    idx = torch.tensor([0, 1])
    with alm.outer_update() as u:  # one block in two chunks through one buffer
        u.add({"a": (r[idx], idx), "b": r})
        idx.copy_(torch.tensor([2, 3]))
        u.add({"a": (r[idx], idx)})
    assert alm.multipliers("a").tolist() == [-4.0, -8.0, -6.0, -8.0]


def test_a_first_lagrangian_refused_by_a_schedule_warning_fixes_no_shape():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("a", cones.Nonpositive(), penalty=100.0),
        ConstraintBlock("b", cones.Nonpositive(), priority=1, penalty=schedules.Harmonic(5.0))],
            method=IALM())  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error", ScheduleWarning)
        with pytest.raises(ScheduleWarning, match="levels 0 and 1"):
            alm.lagrangian(x.sum(), {"a": torch.zeros(100), "b": torch.zeros(1)})
    assert alm.state_dict()["blocks"]["a"]["shape"] is None  # was (100,): the failed call had fixed it
    with warnings.catch_warnings():  # 50 rows: a row of 'a' weighs 2, of 'b' 5/(i+1), inverted for 2 iterations only
        warnings.simplefilter("error")
        alm.lagrangian(
            x.sum(), {"a": torch.zeros(50), "b": torch.zeros(1)}
        )  # was refused: "the block's shape is (100,)"
    assert alm.state_dict()["blocks"]["a"]["shape"] == [50]


def test_a_staged_checkpoint_with_a_wrong_multiplier_names_the_multiplier():
    x, alm = two_level(alm_class=StagedALM, max_stage_iterations=5)
    for _ in range(2):
        alm.lagrangian(x.square().sum(), residuals(x)).backward()
        alm.step()
        alm.update_multipliers(residuals(x.detach()))
    state = alm.state_dict()
    state["multipliers"]["high"] = torch.zeros(5, dtype=F64)
    _, fresh = two_level(alm_class=StagedALM, max_stage_iterations=5)
    with pytest.raises(ValueError, match=r"block 'high': saved multipliers have shape \(5,\)"):  # was: the stage's
        fresh.load_state_dict(state)  # pin or evidence, which are fine
    assert fresh.outer_iteration == 0


@pytest.mark.parametrize("bad", [2.5, "3", {"a": 1}])
def test_staged_max_stage_iterations_of_another_type_is_named(bad):
    x = torch.zeros(1, requires_grad=True)
    with pytest.raises((TypeError, ValueError), match="max_stage_iterations must be a positive int"):
        StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive(), shape=(1,))],
                  max_stage_iterations=bad)  # fmt: skip


@pytest.mark.parametrize("name", ["check_values", "check_schedules"])
def test_a_flag_that_is_not_a_bool_is_named(name):
    x = torch.zeros(1, requires_grad=True)
    with pytest.raises(TypeError, match=f"{name} must be True or False, got str 'no'"):  # "no" read as True before
        HierarchicalALM(
            torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Nonpositive())], **{name: "no"}, method=IALM()
        )
