"""The shell's promises about state: one writer, methods that plug in through the seam and write nothing.

Checked by watching the writes themselves (the table primitives, the penalties, the shell's state attributes)
through every verb: construction with initial multipliers, the first lagrangian, full and chunked updates,
a load, a move, a StagedALM through its stages and pin, a Batch's update and load.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import pytest
import torch

from lexalm import IALM, Batch, ConstraintBlock, HierarchicalALM, StagedALM, cones
from lexalm.method import Advance
from lexalm.multipliers import MultiplierTable
from lexalm.records import Invalid
from lexalm.state import Penalties

STATE = {"_outer", "_state", "_settled", "_version", "_device"}  # the shell's state (the tables are watched apart)


def _inside_apply() -> bool:
    return any(f.function == "_apply" and isinstance(f.frame.f_locals.get("self"), HierarchicalALM)
               for f in inspect.stack()[2:])  # fmt: skip


@pytest.fixture
def writes(monkeypatch):
    """Every write of a table or of the penalties, and whether ``HierarchicalALM._apply`` made it."""
    seen: list[tuple[str, bool]] = []
    for cls, names in ((MultiplierTable, ("allocate", "write", "clear", "load", "to")), (Penalties, ("set", "to"))):
        for name in names:
            original = getattr(cls, name)

            def watched(self, *args, _original=original, _name=f"{cls.__name__}.{name}", **kwargs):
                if inspect.stack()[1].function != "__init__":  # (a new table allocates its declared shape)
                    seen.append((_name, _inside_apply()))
                return _original(self, *args, **kwargs)

            monkeypatch.setattr(cls, name, watched)
    original_setattr = HierarchicalALM.__setattr__

    def setattr_(self, key, value):
        if key in STATE and any(f.function != "__init__" for f in inspect.stack()[1:2]):
            seen.append((f"{type(self).__name__}.{key}", _inside_apply()))
        original_setattr(self, key, value)

    monkeypatch.setattr(HierarchicalALM, "__setattr__", setattr_)
    return seen


def _case7(alm_class=HierarchicalALM, **kwargs):
    x = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                            tolerance_change=1e-15)  # fmt: skip
    blocks = [ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=torch.float64),
              ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=torch.float64)]  # fmt: skip
    return x, alm_class(opt, blocks, **kwargs)


def _res(x):
    return {"high": (x[0] + x[1] - 2).reshape(1), "low": torch.stack([x[0] + x[1], x[2] + 1])}


def _run(x, alm, outer):
    target = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - target).square().sum(), _res(x))
        loss.backward()
        return loss

    for _ in range(outer):
        alm.step(closure)
        alm.update_multipliers(_res(x.detach()))


def test_every_write_of_state_is_made_by_apply(writes):
    """Through every verb of HierarchicalALM, StagedALM (stages ended exactly: the pin's writes too) and Batch, no
    table, penalty or state attribute is written outside HierarchicalALM._apply (construction's own assignments
    aside). Before the redesign the multipliers had 8 writing sites on 4 paths."""
    x, alm = _case7(multipliers={"high": torch.zeros(1, dtype=torch.float64)})
    _run(x, alm, 3)
    with alm.outer_update() as u:
        u.add({"high": _res(x.detach())["high"]})
        u.add({"low": _res(x.detach())["low"]})
    alm.load_state_dict(alm.state_dict())
    alm.to("cpu")
    y, staged = _case7(StagedALM)
    _run(y, staged, 12)
    assert staged.stage == 2 and staged.state_dict()["method_state"]["pin"] is not None  # the pin was made, and added
    staged.load_state_dict(staged.state_dict())
    pairs = [_case7() for _ in range(2)]
    batch = Batch([a for _, a in pairs])
    batch.update_multipliers({n: torch.stack([_res(v.detach())[n] for v, _ in pairs]) for n in ("high", "low")})
    batch.load_state_dict(batch.state_dict())
    outside = sorted({name for name, inside in writes if not inside})
    assert outside == [] and len(writes) > 50


@dataclass(frozen=True)
class Counted:
    """The variant's state, a record: lexalm.records writes it and reads it back, its types checked."""

    updates: int

    def validate(self, context):  # what the types cannot say
        if self.updates != context.view.outer.iteration:
            raise Invalid("updates", f"{self.updates} for outer iteration {context.view.outer.iteration}")


class CountingIALM(IALM):
    """The paper's method with a state of its own (how many updates it has seen) and penalties twice the
    schedules': a variant through the seam, in a few lines (no checkpoint code)."""

    def initial(self, problem):
        return Counted(0)

    def in_force(self, view, state, penalties):
        return {n: 2 * v for n, v in penalties.items()}

    def advance(self, view, state, results, gradient):
        assert view.outer.iteration == state.updates + 1  # the update's new outer state
        return Advance(Counted(state.updates + 1))


def test_a_method_with_its_own_state_plugs_in_checkpoints_included():
    x, alm = _case7(method=CountingIALM())
    assert alm.penalty("high") == 30.0  # the schedule's 15, doubled by the method's in_force
    _run(x, alm, 3)
    assert alm.method_state == Counted(3) and alm.state_dict()["method_state"] == {"updates": 3}
    _, other = _case7(method=CountingIALM())
    for saved, refused in (
        ({"updates": 7}, r"method_state\.updates 7 for outer iteration 3"),  # its validate
        ({"updates": "3"}, r"method_state\.updates must be an int, got '3'"),  # its types
    ):
        with pytest.raises(ValueError, match=refused):
            other.load_state_dict({**alm.state_dict(), "method_state": saved})
        assert other.outer_iteration == 0 and other.method_state == Counted(0)  # nothing written
    other.load_state_dict(alm.state_dict())
    assert other.method_state == Counted(3) and torch.equal(other.multipliers("low"), alm.multipliers("low"))
    with pytest.raises(ValueError, match="method_state must be a mapping of Counted's fields"):  # the paper's: None
        _case7(method=CountingIALM())[1].load_state_dict(_case7(method=IALM())[1].state_dict())
