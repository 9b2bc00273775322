"""The two phases of an outer update and of a load: prepare (every check, nothing written), then apply (the writes).

The case is the OuterUpdate example's: one Nonpositive block of 4 rows, penalty 1, the paper's method, whose update
is λ ← min(0, λ - γ r) (the projection onto -K° = R_-), so residuals r = (1, 2, 3, -1) from λ = 0 give
λ = (-1, -2, -3, 0) by hand.
"""

from __future__ import annotations

import copy

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, OuterUpdate, cones
from lexalm.update import PreparedLoad, PreparedUpdate

R = torch.tensor([1.0, 2.0, 3.0, -1.0])


def _alm() -> HierarchicalALM:
    x = torch.zeros(1, requires_grad=True)
    block = ConstraintBlock("r", cones.Nonpositive(), shape=(4,), penalty=1.0, reduction="sum")
    return HierarchicalALM(torch.optim.SGD([x], lr=0.1), [block], method=IALM())


def _state(alm: HierarchicalALM) -> tuple[int, list[float]]:
    return alm.outer_iteration, alm.multipliers("r").tolist()


class Recording:
    """A host that hands every call on to an ALM and records the names of the host members called."""

    def __init__(self, alm: HierarchicalALM) -> None:
        self.alm, self.calls = alm, []

    def __getattr__(self, name: str):
        self.calls.append(name)
        return getattr(self.alm, name)


def test_an_update_goes_through_the_host_writing_only_at_apply():
    alm = _alm()
    host = Recording(alm)
    update = OuterUpdate(host)
    update.add({"r": (R[:2], torch.tensor([0, 1]))})
    update.add({"r": (R[2:], torch.tensor([2, 3]))})
    prepared = update.prepare()
    assert isinstance(prepared, PreparedUpdate) and prepared.plan.version == alm.host_now().version == 0
    assert set(host.calls) == {"host_now"}  # every read a snapshot: nothing written until apply
    assert _state(alm) == (0, [0.0, 0.0, 0.0, 0.0])  # prepared: nothing written
    assert prepared.apply() == []  # (the paper's method gives no warnings)
    assert host.calls[-1] == "host_write" and host.calls.count("host_write") == 1
    assert _state(alm) == (1, [-1.0, -2.0, -3.0, -0.0])


def test_a_prepared_update_is_refused_once_the_alm_changed():
    alm = _alm()
    update = alm.outer_update()
    update.add({"r": R})
    prepared = update.prepare()
    alm.update_multipliers({"r": torch.ones(4)})  # another update commits first: λ = min(0, -1) each
    with pytest.raises(RuntimeError, match=r"changed since this outer update began.*nothing was written"):
        prepared.apply()
    assert _state(alm) == (1, [-1.0, -1.0, -1.0, -1.0])
    with pytest.raises(RuntimeError, match="this outer update is closed"):
        update.prepare()  # (prepare closed it)
    again = alm.outer_update()
    again.add({"r": R})
    prepared = again.prepare()
    prepared.apply()  # λ = min(0, -1 - r)
    assert _state(alm) == (2, [-2.0, -3.0, -4.0, -0.0])
    with pytest.raises(RuntimeError, match="changed since this outer update began"):
        prepared.apply()  # once only
    assert _state(alm) == (2, [-2.0, -3.0, -4.0, -0.0])


def _hooked() -> tuple[HierarchicalALM, list[str]]:
    alm, calls = _alm(), []
    alm.register_load_state_dict_pre_hook(lambda opt, sd: calls.append("pre"))
    alm.register_load_state_dict_post_hook(lambda opt: calls.append(f"post at i={opt.outer_iteration}"))
    return alm, calls


def test_a_prepared_load_writes_nothing_until_applied():
    source = _alm()
    source.update_multipliers({"r": R})
    alm, calls = _hooked()
    prepared = alm.prepare_load(source.state_dict())
    assert isinstance(prepared, PreparedLoad)
    assert calls == ["pre"] and _state(alm) == (0, [0.0, 0.0, 0.0, 0.0])
    prepared.apply()
    assert calls == ["pre", "post at i=1"] and _state(alm) == (1, [-1.0, -2.0, -3.0, -0.0])


def test_a_prepared_load_is_refused_after_another_commit_without_its_post_hooks():
    source = _alm()
    source.update_multipliers({"r": R})
    alm, calls = _hooked()
    prepared = alm.prepare_load(source.state_dict())
    alm.update_multipliers({"r": torch.ones(4)})
    with pytest.raises(RuntimeError, match=r"changed since this plan was made.*nothing was written"):
        prepared.apply()
    assert calls == ["pre"] and _state(alm) == (1, [-1.0, -1.0, -1.0, -1.0])


def test_a_refused_prepare_load_writes_nothing():
    alm, calls = _hooked()
    saved = _alm().state_dict()
    saved["multipliers"] = {"r": torch.ones(4)}  # outside -K° = R_-
    with pytest.raises(ValueError, match="'r'"):
        alm.prepare_load(saved)
    assert calls == ["pre"] and _state(alm) == (0, [0.0, 0.0, 0.0, 0.0])


def test_a_preview_s_shapes_are_its_tables_without_copying_them():
    """TablesView.shape follows allocate and load writes as the materialized preview does (the truth here: the shape
    of the values it would write), and reads no values: a shape read copied the 320k-row table of every block it was
    asked of (twice an update, in the default's evidence)."""
    from lexalm.multipliers import Checked
    from lexalm.tables import Tables, Write

    blocks = {"declared": ConstraintBlock("declared", cones.Zero(), shape=(3,)),
              "free": ConstraintBlock("free", cones.Zero())}  # fmt: skip
    tables = Tables(blocks, torch.device("cpu"), ("multipliers",))
    cases = [  # the writes, and the shapes they leave (by hand: declared, free)
        ((), ((3,), None)),
        ((Write.allocate("multipliers", "free", (4,)),), ((3,), (4,))),
        ((Write.allocate("multipliers", "free", (4,)), Write.rows("multipliers", "free", None, torch.ones(4))),
         ((3,), (4,))),
        ((Write.allocate("multipliers", "declared", (3,)), Write.allocate("multipliers", "declared", (5,))),
         ((3,), None)),  # a second allocate keeps the table
        ((Write.load("multipliers", "free", Checked(None, None)),), ((3,), None)),
        ((Write.load("multipliers", "declared", Checked(None, None)),), ((3,), None)),
        ((Write.load("multipliers", "free", Checked((2,), torch.zeros(2))),), ((3,), (2,))),
    ]  # fmt: skip
    for writes, expected in cases:
        for name, want in zip(blocks, expected, strict=True):
            view = tables.preview(writes)
            assert view.shape(name) == want, (name, writes)
            assert view._cache == {}, writes  # nothing materialized
            assert view._table("multipliers", name)[0] == want, (name, writes)  # as the materialized preview


def test_a_preview_then_more_writes_reads_only_the_tables_they_write():
    """TablesView.then keeps the tables the view has read that the new writes leave alone (the same tensor, not a
    second copy) and applies the new writes to the ones they touch (values by hand)."""
    from lexalm.tables import Tables, Write

    blocks = {n: ConstraintBlock(n, cones.Zero(), shape=(3,)) for n in ("a", "b")}
    tables = Tables(blocks, torch.device("cpu"), ("multipliers",))
    first = tables.preview([Write.allocate("multipliers", n, (3,)) for n in blocks])
    a, b = first.values("multipliers", "a"), first.values("multipliers", "b")
    after = first.then([Write.rows("multipliers", "b", torch.tensor([1]), torch.tensor([5.0]))])
    assert after.values("multipliers", "a") is a
    assert after.values("multipliers", "b").tolist() == [0.0, 5.0, 0.0] and b.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the default's: no gradients (no step ran)
@pytest.mark.parametrize("method", [IALM(), None], ids=["IALM", "default"])
def test_update_multipliers_keeps_nothing_of_the_callers_index(method):
    """update_multipliers stages its one chunk without copying the index (it commits before returning): the index
    refilled afterwards, as a loop's buffer is, moves nothing of the ALM's."""
    x = torch.zeros(2, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("r", cones.Nonpositive(), shape=(6,), penalty=2.0 if method else None),
        ConstraintBlock("s", cones.Nonpositive(), priority=1, penalty=1.0 if method else None)],
        check_schedules=False, **({"method": method} if method else {}))  # fmt: skip
    index = torch.tensor([4, 0, 2])
    for _ in range(3):
        alm.update_multipliers({"r": (torch.tensor([1.0, -1.0, 3.0]), index), "s": torch.tensor([0.5])})
    before = copy.deepcopy(alm.state_dict())
    index.copy_(torch.tensor([1, 3, 5]))
    after = alm.state_dict()
    assert torch.equal(before["multipliers"]["r"], after["multipliers"]["r"])
    assert alm.multipliers("r")[[1, 3, 5]].abs().sum() == 0  # the rows never given hold no multiplier
    assert repr(before) == repr(after)
