"""The record codec (lexalm.records) against hand-written expectations, and checkpoints through it: format 3's
layout, and format-2 state dicts (tests/data/format2_*.pt, written by the code before format 3) that load and
continue bit for bit as that code continued them."""

from __future__ import annotations

import importlib.util
import io
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import pytest
import torch
from torch import Tensor

from lexalm import ConstraintBlock, StagedALM, cones, records
from lexalm.methods.stage_state import Progress
from lexalm.records import BLOCKS, HOST, NONFINITE, PARAMETERS, Invalid, Where

DATA = Path(__file__).parent / "data"
F64 = torch.float64


@dataclass(frozen=True)
class Inner:
    count: int
    ratio: Annotated[float, NONFINITE] = math.nan

    def validate(self, context):
        if self.count < 0:
            raise Invalid("count", f"must be >= 0, got {self.count}")


@dataclass(frozen=True)
class Outer:
    flag: bool
    name: str
    level: float | None
    scores: tuple[float, ...]
    pair: tuple[int, str]
    by_level: Mapping[int, Inner]
    tags: frozenset[str]
    mode: Literal["a", "b"]
    table: Tensor
    mask: Annotated[Tensor, HOST]
    blocks: Annotated[Mapping[str, Tensor], BLOCKS]
    params: Annotated[tuple[Tensor, ...] | None, PARAMETERS] = None


PARAM = torch.zeros(2, dtype=torch.float32)
WHERE = Where(torch.device("cpu"), {"a": torch.float32}, (PARAM,))


def _outer() -> Outer:
    return Outer(True, "n", 0.5, (1.0, 2.0), (3, "x"), {1: Inner(2, math.inf)}, frozenset({"z", "y"}), "b",
                 torch.tensor([1.0, 2.0], dtype=F64), torch.tensor([True, False]), {"a": torch.tensor([0.25])},
                 (torch.tensor([1.0, -1.0]),))  # fmt: skip


def test_a_record_dumps_to_plain_values_that_torch_load_reads_with_weights_only():
    record = _outer()
    out = records.dump(record)
    assert {k: v for k, v in out.items() if k not in ("table", "mask", "blocks", "params")} == {
        "flag": True, "name": "n", "level": 0.5, "scores": [1.0, 2.0], "pair": [3, "x"],
        "by_level": {1: {"count": 2, "ratio": math.inf}}, "tags": ["y", "z"], "mode": "b"}  # fmt: skip
    assert out["table"].tolist() == [1.0, 2.0] and out["table"] is not record.table  # a copy
    assert out["blocks"]["a"].tolist() == [0.25] and out["params"][0].tolist() == [1.0, -1.0]
    buf = io.BytesIO()
    torch.save(out, buf)
    buf.seek(0)
    again = torch.load(buf, weights_only=True)
    assert again["tags"] == ["y", "z"] and again["by_level"][1]["ratio"] == math.inf


def test_a_record_round_trips_through_copies_of_its_tensors():
    record = _outer()
    saved = records.dump(record)
    back = records.load(Outer, saved, "rec", WHERE)
    assert back.by_level == {1: Inner(2, math.inf)} and back.tags == frozenset({"y", "z"}) and back.pair == (3, "x")
    assert back.scores == (1.0, 2.0) and back.level == 0.5 and back.mode == "b" and back.flag is True
    for name in ("table", "mask"):
        assert torch.equal(getattr(back, name), getattr(record, name))
    assert torch.equal(back.blocks["a"], record.blocks["a"]) and torch.equal(back.params[0], record.params[0])
    saved["table"][0] = 7.0
    assert back.table[0] == 1.0  # the loaded record owns its tensors
    assert records.load(Outer, {**saved, "level": 2}, "rec", WHERE).level == 2.0  # an int where a float is wanted
    assert isinstance(records.load(Outer, {**saved, "level": 2}, "rec", WHERE).level, float)
    assert records.load(Outer, {**saved, "params": None}, "rec", WHERE).params is None


def _with(**changes):
    return {**records.dump(_outer()), **changes}


@pytest.mark.parametrize(
    "saved, message",
    [
        (_with(flag=1), "rec.flag must be a bool, got 1"),
        (_with(name=3), "rec.name must be a str, got 3"),
        (_with(level="x"), "rec.level must be a float, got 'x'"),
        (_with(level=True), "rec.level must be a float, got True"),
        (_with(level=math.inf), "rec.level must be finite, got inf"),
        (_with(scores=[1.0, "x"]), r"rec.scores\[1\] must be a float, got 'x'"),
        (_with(scores=[1.0, math.nan]), r"rec.scores\[1\] must be finite, got nan"),
        (_with(pair=[3]), "rec.pair must be a list of 2, got"),
        (_with(pair=[3.0, "x"]), r"rec.pair\[0\] must be an int, got 3.0"),
        (_with(by_level={"1": {"count": 2, "ratio": 0.0}}), "rec.by_level must have int keys, got '1'"),
        (_with(by_level={True: {"count": 2, "ratio": 0.0}}), "rec.by_level must have int keys, got True"),
        (_with(by_level={1: {"count": 2}}), r"rec.by_level\[1\] must give Inner's fields \['count', 'ratio'\]; it"),
        (_with(by_level={1: {"count": True, "ratio": 0.0}}), r"rec.by_level\[1\].count must be an int, got True"),
        (_with(by_level={1: {"count": -1, "ratio": 0.0}}), r"rec.by_level\[1\].count must be >= 0, got -1"),  # validate
        (_with(tags="yz"), "rec.tags must be a list, got 'yz'"),
        (_with(mode="c"), "rec.mode must be one of 'a', 'b', got 'c'"),
        (_with(table=[1.0, 2.0]), r"rec.table must be a tensor with data, got \[1.0, 2.0\]"),
        (_with(table=torch.tensor([1.0, math.inf])), "rec.table must be finite"),
        (_with(blocks={"zz": torch.zeros(1)}), r"rec.blocks\['zz'\]: 'zz' is not a block"),
        (_with(blocks={"a": torch.zeros(1, dtype=torch.long)}), r"rec.blocks\['a'\] must be a floating-point tensor"),
        (_with(params=[torch.zeros(3)]), "rec.params must be 1 tensors shaped as the optimizer's parameters"),
        (_with(params=[]), "rec.params must be 1 tensors shaped as the optimizer's parameters"),
        (_with(extra=1), r"rec must give Outer's fields .*; it has no field \['extra'\]"),
        ([1, 2], r"rec must be a mapping of Outer's fields"),
    ],
)
def test_each_kind_of_wrong_input_is_named_by_its_path(saved, message):
    with pytest.raises(ValueError, match=f"^{message}"):
        records.load(Outer, saved, "rec", WHERE)


def test_a_non_finite_float_loads_only_where_its_field_is_marked():
    saved = _with(by_level={1: {"count": 0, "ratio": math.nan}, 2: {"count": 0, "ratio": -math.inf}})
    loaded = records.load(Outer, saved, "rec", WHERE)
    assert math.isnan(loaded.by_level[1].ratio) and loaded.by_level[2].ratio == -math.inf  # ratio: NONFINITE
    with pytest.raises(ValueError, match=r"rec\.level must be finite, got nan"):
        records.load(Outer, _with(level=math.nan), "rec", WHERE)


def test_tensors_go_to_the_tables_device_the_host_or_beside_their_parameter_cast_as_marked():
    """The tables' device for plain and per-block tensors (the meta device stands in for an accelerator); a
    per-block table in its block's dtype, a plain one in its own; masks on the host; parameter copies in their
    parameter's dtype, on its device; and ``to`` moves all but the host's and the parameters'."""
    meta = Where(torch.device("meta"), {"a": torch.float32}, (PARAM,))
    saved = _with(blocks={"a": torch.tensor([0.25], dtype=F64)}, params=[torch.tensor([1.0, -1.0], dtype=F64)])
    loaded = records.load(Outer, saved, "rec", meta)
    assert loaded.table.device.type == "meta" and loaded.table.dtype == F64
    assert loaded.blocks["a"].device.type == "meta" and loaded.blocks["a"].dtype == torch.float32
    assert loaded.mask.device.type == "cpu" and loaded.mask.dtype == torch.bool
    assert loaded.params[0].device.type == "cpu" and loaded.params[0].dtype == torch.float32
    moved = records.to(_outer(), torch.device("meta"))
    assert moved.table.device.type == "meta" and moved.blocks["a"].device.type == "meta"
    assert moved.mask.device.type == "cpu" and moved.params[0].device.type == "cpu"
    assert moved.by_level == {1: Inner(2, math.inf)} and moved.tags == frozenset({"y", "z"})
    assert records.to(None, torch.device("meta")) is None


def test_none_is_the_record_of_a_method_without_state():
    assert records.dump(None) is None and records.load(type(None), None, "rec", WHERE) is None
    with pytest.raises(ValueError, match=r"^rec must be None, got \{'count': 1\}"):
        records.load(type(None), {"count": 1}, "rec", WHERE)


# ---------------------------------------------------------------------------------------------------- checkpoints
def _runs():
    """tests/data/format2.py: the runs behind the format-2 fixtures (not a package: imported by its path)."""
    spec = importlib.util.spec_from_file_location("format2_runs", DATA / "format2.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _fixture(name):
    return torch.load(DATA / f"format2_{name}.pt", weights_only=True)


# The outer updates each continuation repeats bit for bit: until the first at which the pin grows after an inexact
# solve (23ba5d2: the old code grew it only after a stationary one), which then moves the iterates by at most 4e-18
# (staged) and 3.2e-10 (exact) to the end, its multipliers and penalty too.
SAME_UNTIL = {"staged": 7, "exact": 4}


@pytest.mark.parametrize("name", ["staged", "exact"])
def test_a_format_2_state_dict_continues_as_the_code_that_wrote_it_continued(name):
    """StagedALM mid-stage (its pin and calm window) and the default ShiftAware in its exact regime (LBFGS: its pin):
    loaded here and continued, the iterates equal those of the code before format 3 bit for bit until the pin's rule
    changed, within 1e-9 after, with the same outer iterations, statuses, stages and shifts."""
    fixture, runs = _fixture(name), _runs()
    assert fixture["alm"]["format_version"] == 2
    got, want = runs.continued(name, fixture["alm"], fixture["x"]), fixture["continued"]
    same = SAME_UNTIL[name]
    assert torch.equal(got["x"][:same], want["x"][:same])
    assert torch.allclose(got["x"], want["x"], rtol=0, atol=1e-9) and got["outer_iteration"] == want["outer_iteration"]
    assert got["statuses"] == want["statuses"]
    if name == "staged":
        assert got["stage"] == want["stage"] and got["stage_ends"] == want["stage_ends"] == [2, 10]
        assert all(torch.equal(got["shifts"][n], want["shifts"][n]) for n in want["shifts"])


def test_an_old_state_dict_of_the_default_s_inexact_regime_is_refused_saying_why():
    """The default mid-hold under Adam (float32: its inexact regime of one level at a time, before 0.6): this
    version's inexact regime keeps other evidence, so it cannot continue; the refusal says so and what to do, and
    changes nothing."""
    runs, saved = _runs(), _fixture("shift")["alm"]
    _, alm = runs.start("shift")
    with pytest.raises(ValueError, match=r"before 0\.6 \(format 2 or 3\) in the middle of the default method's"):
        alm.load_state_dict(saved)
    assert alm.outer_iteration == 0 and alm.method_state.ladder.freezes == ()


def test_a_format_2_staged_state_reads_as_written():
    """Field by field, against the values the fixture's run had (stage 0 ended exactly at its second update; level
    0's rows x0 - 1 and x0 + 1 cannot both vanish: their least violation shift is (-1, 1), so the pin starts at
    -w s = (1, -1))."""
    runs, saved = _runs(), _fixture("staged")["alm"]
    _, alm = runs.start("staged")
    alm.load_state_dict(saved)
    state, old = alm.method_state, saved["stages"]
    assert (state.stage, state.ends, state.boost, state.capped, state.calm) == (1, (2,), 1.0, {}, {})
    assert state.pin.combination["high"].tolist() == [1.0, -1.0] and state.pin.scale == 1.0
    assert torch.equal(state.pin.params[0], old["pin"]["params"][0]) and state.pin.rises == 0
    assert state.progress.seen["low"].tolist() == [True, True] and state.progress.confirmed["low"].tolist() == [
        False, False]  # fmt: skip
    assert len(state.progress.window) == 2 and torch.equal(state.progress.window[1]["low"], old["window"][1]["low"])
    assert state.progress.grad == old["evidence"]["grad"] and state.progress.missing == math.inf
    again = alm.state_dict()  # format 4: the same state, in the records' layout
    assert again["format_version"] == 4 and again["method_state"]["ends"] == [2]
    assert again["method_settings"] == {**old["settings"]} and set(again["method_tables"]) == {"shifts", "estimates"}
    assert again["method_state"]["pin"]["combination"]["high"].tolist() == [1.0, -1.0]


def test_older_format_2_variants_take_the_values_a_new_stage_starts_with():
    """Entries that older lexalm did not write (evidence, confirmed rows, window, pin, boost, settings) load as
    a stage begins without them; no settings is said."""
    runs, saved = _runs(), _fixture("staged")["alm"]
    old = {k: v for k, v in saved["stages"].items() if k not in ("evidence", "window", "pin", "boost", "settings")}
    _, alm = runs.start("staged")
    with pytest.warns(UserWarning, match="records no settings"):
        alm.load_state_dict({**saved, "stages": old})
    state = alm.method_state
    assert state.progress == Progress() and state.pin is None and state.boost == 1.0 and state.stage == 1
    no_confirmed = {k: v for k, v in saved["stages"]["evidence"].items() if k != "confirmed"}
    alm.load_state_dict({**saved, "stages": {**saved["stages"], "evidence": no_confirmed}})
    assert alm.method_state.progress.confirmed == {} and alm.method_state.progress.seen["low"].tolist() == [True] * 2


def test_a_malformed_format_2_value_is_named_by_its_format_3_path():
    runs = _runs()
    saved = _fixture("staged")["alm"]
    evidence = {**saved["stages"]["evidence"], "grad_max": "x"}
    _, alm = runs.start("staged")
    with pytest.raises(ValueError, match=r"^state dict method_state\.progress\.grad_max must be a float, got 'x'$"):
        alm.load_state_dict({**saved, "stages": {**saved["stages"], "evidence": evidence}})
    assert alm.outer_iteration == 0 and alm.stage == 0
    exact = _fixture("exact")["alm"]
    _, other = runs.start("exact")
    stages = {**exact["shift_aware"]["stages"], "stage": "one"}
    with pytest.raises(ValueError, match=r"^state dict method_state\.stages\.stage must be an int, got 'one'"):
        other.load_state_dict({**exact, "shift_aware": {**exact["shift_aware"], "stages": stages}})
    settings = {**exact["shift_aware"]["settings"], "window": 5}
    with pytest.raises(ValueError, match=r"ran with other settings: window 5 there, 4 here"):
        other.load_state_dict({**exact, "shift_aware": {**exact["shift_aware"], "settings": settings}})
    assert other.outer_iteration == 0
    with pytest.raises(ValueError, match="format version 5; this lexalm reads versions 1 to 4"):
        other.load_state_dict({**exact, "format_version": 5})


def test_equal_per_level_caps_are_the_same_setting_as_one_cap():
    """max_stage_iterations=[9, 9] on two levels is 9 (a format-2 file recorded the list as given)."""
    saved = _fixture("staged")["alm"]

    def staged(caps):
        x = torch.zeros(3, dtype=F64, requires_grad=True)
        return StagedALM(torch.optim.LBFGS([x]), [
            ConstraintBlock("high", cones.Zero(), priority=0, shape=(2,), dtype=F64),
            ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=F64),
        ], window=4, max_stage_iterations=caps)  # fmt: skip

    listed = {**saved, "stages": {**saved["stages"], "settings": {**saved["stages"]["settings"],
                                                                 "max_stage_iterations": [9, 9]}}}  # fmt: skip
    staged(9).load_state_dict(listed)
    staged([9, 9]).load_state_dict(staged(9).state_dict())
    with pytest.raises(ValueError, match="ran with other settings: max_stage_iterations 9 there, 8 here"):
        staged(8).load_state_dict(listed)
