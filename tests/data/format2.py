"""The runs behind ``format2_*.pt``: state dicts of format 2 and how the code that wrote them continued from them.

Each run builds an ALM, trains it to a point mid-run and saves its ``state_dict()`` (format 2); then a fresh ALM
loads it and continues, and the fixture keeps the iterate after every outer update and the state at the end. The
fixtures were written by lexalm at the commit before format 3 (c8237b0) with

    cd <a checkout of c8237b0> && PYTHONPATH=. python <repository>/tests/data/format2.py <repository>/tests/data

``tests/test_records.py`` loads them into this lexalm and continues the same way: the numbers must be equal, bit for
bit, until the pin's rule changed (23ba5d2; the test says where), close after. Only the public API of both versions
is used here.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import torch

from lexalm import ConstraintBlock, HierarchicalALM, StagedALM, cones

F64 = torch.float64


def staged(x: torch.Tensor) -> StagedALM:
    """A StagedALM over LBFGS: level 0 infeasible (x0 = 1 and x0 = -1: its least violation shifts both rows), so
    stage 0 ends exactly and leaves a pin; level 1 a two-row Nonpositive block."""
    opt = torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                            tolerance_change=1e-15, history_size=4)  # fmt: skip
    return StagedALM(opt, [
        ConstraintBlock("high", cones.Zero(), priority=0, shape=(2,), dtype=F64),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=F64),
    ], window=4)  # fmt: skip


def staged_residuals(x: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"high": torch.stack([x[0] - 1, x[0] + 1]), "low": torch.stack([x[0] + x[1] + 1, x[2] + 1])}


def staged_outer(alm: StagedALM, x: torch.Tensor, max_iter: int) -> None:
    """One outer iteration: an LBFGS step of at most ``max_iter`` iterations (2: not stationary), then the update."""
    alm.optimizer.param_groups[0]["max_iter"] = max_iter
    target = torch.tensor([1.0, 2.0, 3.0], dtype=F64)

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - target).square().sum(), staged_residuals(x))
        loss.backward()
        return loss

    alm.step(closure)
    alm.update_multipliers(staged_residuals(x.detach()))


STAGED_BEFORE = [200, 200, 1, 1]  # stage 0 ends exactly (its pin made), then updates of inexact solves
STAGED_AFTER = [1, 1, 1, 1, 200, 200, 200, 200, 200, 200, 200, 200]  # the calm window, then exact solves to the end


def shift_aware(x: torch.Tensor) -> HierarchicalALM:
    """The default method under Adam in float32 (its inexact regime): three levels, the middle one infeasible."""
    return HierarchicalALM(torch.optim.Adam([x], lr=2e-2), [
        ConstraintBlock("a", cones.Nonpositive(), priority=0, shape=(1,)),
        ConstraintBlock("b", cones.Zero(), priority=1, shape=(2,)),
        ConstraintBlock("c", cones.Nonpositive(), priority=2, shape=(1,)),
    ])  # fmt: skip


def shift_residuals(x: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"a": (x[0] + x[1] - 1).reshape(1), "b": torch.stack([x[0] - 2, x[1] - 2]), "c": (x[2] + 1).reshape(1)}


def shift_outer(alm: HierarchicalALM, x: torch.Tensor, steps: int = 40) -> None:
    for _ in range(steps):
        alm.zero_grad()
        alm.lagrangian(x.square().sum(), shift_residuals(x)).backward()
        alm.step()
    alm.update_multipliers(shift_residuals(x.detach()))


def exact(x: torch.Tensor) -> HierarchicalALM:
    """The default method under LBFGS in float64: its exact regime from the first update (case 7 of the reference
    cases)."""
    opt = torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                            tolerance_change=1e-15, history_size=4)  # fmt: skip
    return HierarchicalALM(opt, [
        ConstraintBlock("high", cones.Nonnegative(), priority=0, shape=(1,), dtype=F64),
        ConstraintBlock("low", cones.Nonpositive(), priority=1, shape=(2,), dtype=F64),
    ])  # fmt: skip


def exact_residuals(x: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"high": (x[0] + x[1] - 2).reshape(1), "low": torch.stack([x[0] + x[1], x[2] + 1])}


def exact_outer(alm: HierarchicalALM, x: torch.Tensor) -> None:
    target = torch.tensor([1.0, 2.0, 3.0], dtype=F64)

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - target).square().sum(), exact_residuals(x))
        loss.backward()
        return loss

    alm.step(closure)
    alm.update_multipliers(exact_residuals(x.detach()))


def start(name: str) -> tuple[torch.Tensor, object]:
    """A fresh run's parameters and ALM."""
    if name == "staged":
        x = torch.tensor([0.0, 0.0, 0.0], dtype=F64, requires_grad=True)
        return x, staged(x)
    if name == "shift":
        x = torch.tensor([0.5, -0.5, 0.0], requires_grad=True)
        return x, shift_aware(x)
    x = torch.tensor([1.0, 2.0, 3.0], dtype=F64, requires_grad=True)
    return x, exact(x)


def outer(name: str, alm: object, x: torch.Tensor, k: int, after: bool) -> None:
    """The ``k``-th outer iteration before the save (``after``: since the load)."""
    if name == "staged":
        staged_outer(alm, x, (STAGED_AFTER if after else STAGED_BEFORE)[k])
    elif name == "shift":
        shift_outer(alm, x)
    else:
        exact_outer(alm, x)


RUNS = {"staged": (len(STAGED_BEFORE), len(STAGED_AFTER)), "shift": (7, 12), "exact": (4, 8)}


def continued(name: str, saved: dict, x_saved: torch.Tensor) -> dict:
    """Load ``saved`` into a fresh run, continue it, and say what it reached."""
    x, alm = start(name)
    alm.load_state_dict(saved)
    with torch.no_grad():
        x.copy_(x_saved)
    xs = []
    for k in range(RUNS[name][1]):
        outer(name, alm, x, k, after=True)
        xs.append(x.detach().clone())
    blocks = [b.name for b in alm.blocks]
    out = {"x": torch.stack(xs), "outer_iteration": alm.outer_iteration,
           "multipliers": {n: alm.multipliers(n) for n in blocks}, "penalties": {n: alm.penalty(n) for n in blocks},
           "statuses": [lv.status for lv in alm.report().levels]}  # fmt: skip
    if name == "staged":
        out.update(stage=alm.stage, stage_ends=alm.stage_ends, shifts={n: alm.shift(n) for n in blocks})
    return out


def main(folder: Path) -> None:
    for name, (before, _) in RUNS.items():
        x, alm = start(name)
        for k in range(before):
            outer(name, alm, x, k, after=False)
        saved = alm.state_dict()
        assert saved["format_version"] == 2
        x_saved = x.detach().clone()
        kept = copy.deepcopy(saved)  # (a loaded optimizer steps the state dict's tensors in place: Adam's moments)
        torch.save({"alm": kept, "x": x_saved, "continued": continued(name, saved, x_saved)},
                   folder / f"format2_{name}.pt")  # fmt: skip


if __name__ == "__main__":
    main(Path(sys.argv[1]))
