"""What a checkpoint of a :class:`~lexalm.HierarchicalALM` says about its problem, and what must match to load it.

A state dict (format 2) carries, beside the tables, a record of every block: its
level (which blocks share one, in which order; not the priority numbers, of which
only the order matters), cone or set (type and parameters), reduction, shape (once
known) and penalty at the saved outer iteration, and the class that wrote it. Loading compares the
records with the loading ALM's and refuses any difference, naming it: multipliers
are only meaningful for the problem they were computed on (another cone flips their
sign, another level order or reduction changes their scale, another schedule
changes the next inner loop). The dtype may differ (the tables are cast, as
:meth:`torch.optim.Optimizer.load_state_dict` casts state). Format 1 (lexalm 0.1.0:
names, shapes and priorities only) is read too, and checked as far as it can be.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import torch
from torch import Tensor

from ._checks import nonnegative_int
from .block import ConstraintBlock
from .cones import ConvexSet
from .report import RowStats
from .state import OuterState
from .status import VERDICTS, Point
from .weights import table_rows

__all__ = [
    "FORMAT_VERSION",
    "Writer",
    "block_record",
    "check_optimizer_groups",
    "cone_record",
    "dump_history",
    "dump_outer",
    "load_figures",
    "load_history",
    "load_outer",
    "load_verdicts",
    "mismatches",
    "read",
    "upgrade",
]

FORMAT_VERSION = 2


def cone_record(cone: ConvexSet) -> dict[str, Any]:
    """A cone or set as a checkpoint records it: its class and its parameters (its attributes).

    Numbers, strings and tensors are kept as they are, sequences and arrays as tensors or lists; anything else by
    its ``repr``, or, where that names an address (a default ``object.__repr__``), by its type only (two such sets
    of the same type then compare equal: give your set a ``__repr__`` that says what it is).

    Example:
        >>> from lexalm import cones
        >>> from lexalm.checkpoint import cone_record
        >>> cone_record(cones.Box(-1.0, 2.0))
        {'type': 'lexalm.cones.Box', 'params': {'lower': -1.0, 'upper': 2.0}}
    """
    return {"type": f"{type(cone).__module__}.{type(cone).__qualname__}",
            "params": {k: _param(v) for k, v in sorted(vars(cone).items())}}  # fmt: skip


def _param(value: object) -> object:
    if isinstance(value, Tensor):
        return value.detach().cpu().clone()
    if isinstance(value, (str, bool, numbers.Real)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_param(v) for v in value]
    if hasattr(value, "__array__") and hasattr(value, "dtype"):  # a numpy array or scalar
        return torch.as_tensor(value).detach().cpu().clone()
    text = repr(value)
    return f"<{type(value).__qualname__}>" if " at 0x" in text else text


def block_record(block: ConstraintBlock, level: int, shape: tuple[int, ...] | None, penalty: float) -> dict[str, Any]:
    """What a checkpoint says of one block (``penalty``: its penalty at the saved outer iteration)."""
    return {
        "level": level,
        "cone": cone_record(block.cone),
        "reduction": block.reduction,
        "shape": None if shape is None else list(shape),
        "penalty": penalty,
    }


def _same(a: object, b: object) -> bool:
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        return (isinstance(a, Tensor) and isinstance(b, Tensor) and a.shape == b.shape and a.dtype == b.dtype
                and torch.equal(a.cpu(), b.cpu()))  # fmt: skip
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0)
    return a == b


def _show(value: object) -> str:
    if isinstance(value, Mapping) and "type" in value and "params" in value:
        params = ", ".join(f"{k}={_show(v)}" for k, v in value["params"].items())
        return f"{str(value['type']).rsplit('.', 1)[-1]}({params})"
    if isinstance(value, Tensor):
        return f"tensor{tuple(value.shape)}" if value.numel() > 4 else repr(value.tolist())
    return repr(value)


def mismatches(saved: Mapping[str, Any], ours: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Every difference between a state dict's block records and this ALM's, as sentences (empty: they match).

    Args:
        saved: The state dict's ``blocks`` entry.
        ours: This ALM's records (:func:`block_record`), by block name.
    """
    if not isinstance(saved, Mapping):
        return [f"its 'blocks' entry is not a mapping ({type(saved).__name__})"]
    if set(saved) != set(ours):
        return [f"it has blocks {sorted(saved)}, this one has {sorted(ours)}"]
    out = []
    for name, mine in ours.items():
        theirs = saved[name]
        if not isinstance(theirs, Mapping):
            out.append(f"block {name!r}: its record is not a mapping")
            continue
        for key, value in mine.items():
            if key not in theirs:
                out.append(f"block {name!r}: its record lacks {key!r}")
            elif key == "shape" and (value is None or theirs[key] is None):
                continue  # a shape not known yet on one side: the tables' own check decides
            elif not _same(theirs[key], value):
                out.append(f"block {name!r}: {key} {_show(theirs[key])} in the state dict, {_show(value)} here")
    return out


def _norms(figures: object) -> object:
    """Format 1's figures ``[sum violation², max, sum shift², max]`` as format 2's ``[2-norm, max, 2-norm, max]``."""
    if not isinstance(figures, Tensor) or figures.shape != (4,):
        return figures  # malformed: the loader says so
    return torch.stack([figures[0].sqrt(), figures[1], figures[2].sqrt(), figures[3]])


def upgrade(state_dict: Mapping[str, Any], ours: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """A format-1 state dict in format 2, its missing records taken from ``ours`` (all but names, shapes, levels).

    Format 1 recorded per block only its shape and priority: the levels are derived from the priorities' order,
    the rest cannot be checked. It was written by HierarchicalALM, or by StagedALM when it has a ``stages`` entry.
    """
    state = dict(state_dict)
    blocks = state.get("blocks")
    if not isinstance(blocks, Mapping) or not all(isinstance(r, Mapping) and "priority" in r for r in blocks.values()):
        raise ValueError("state dict (format 1) has no valid 'blocks' entry")
    priorities = sorted({r["priority"] for r in blocks.values()})
    state["blocks"] = {
        n: {**ours.get(n, {}), "level": priorities.index(r["priority"]), "shape": r.get("shape")}
        for n, r in blocks.items()
    }
    state["last_update"] = {
        n: {"figures": _norms(s), "rows": r} for n, (s, r) in dict(state.get("last_update", {})).items()
    }
    state["method"] = "StagedALM" if "stages" in state else "HierarchicalALM"
    state["format_version"] = FORMAT_VERSION
    return state


def dump_history(points: tuple[Point, ...]) -> Tensor:
    """A level's history as a float64 tensor, one row per point: iteration, shift, violation, rates."""
    if not points:
        return torch.zeros(0, 3, dtype=torch.float64)
    return torch.tensor([[p.iteration, p.shift, p.violation, *p.rates] for p in points], dtype=torch.float64)


def load_history(saved: object, levels: int, iteration: int) -> tuple[tuple[Point, ...], ...]:
    """The status rule's history from a state dict's ``history`` entry (none in format 1: the statuses start over).

    Raises:
        ValueError: the entry is malformed (wrong number of levels, non-finite values, iterations out of order).
    """
    if saved is None:
        return ()
    if not isinstance(saved, (list, tuple)) or len(saved) not in (0, levels):
        raise ValueError(f"state dict 'history' is not one table per level ({levels})")
    history = []
    for t in saved:
        if not isinstance(t, Tensor) or t.ndim != 2 or t.shape[1] < 3 or not bool(torch.isfinite(t).all()):
            raise ValueError("state dict 'history' entry is malformed")
        rows = t.tolist()
        steps = [int(r[0]) for r in rows]
        if steps != sorted(steps) or (steps and (steps[0] < 1 or steps[-1] > iteration)):
            raise ValueError("state dict 'history' iterations are out of order or beyond outer_iteration")
        history.append(tuple(Point(int(r[0]), tuple(r[3:]), r[1], r[2]) for r in rows))
    return tuple(history)


def load_figures(
    saved: object,
    blocks: Mapping[str, ConstraintBlock],
    shapes: Mapping[str, tuple[int, ...] | None],
    device: torch.device,
) -> dict[str, RowStats]:
    """The last update's figures from a state dict's ``last_update`` entry (``shapes``: the tables' known ones).

    Raises:
        ValueError: an entry of an unknown block, or one that is not four finite floats and a row count within the
            block's rows.
    """
    figures = {}
    for n, entry in saved.items() if isinstance(saved, Mapping) else [("?", None)]:
        s, r = (entry.get("figures"), entry.get("rows")) if isinstance(entry, Mapping) else (None, None)
        shape = shapes.get(n)
        if (
            n not in blocks
            or not isinstance(s, Tensor)
            or s.shape != (4,)
            or not s.is_floating_point()
            or s.device.type == "meta"
            or not bool(torch.isfinite(s).all())
            or isinstance(r, bool)
            or not isinstance(r, int)
            or r < 0
            or (shape is not None and r > table_rows(blocks[n], shape))
        ):
            raise ValueError(f"state dict 'last_update' entry {n!r} is malformed: {entry!r:.120}")
        figures[n] = RowStats(s.to(device=device), r)
    return figures


def load_verdicts(saved: object, levels: int) -> tuple[str, ...]:
    """The standing verdicts from a state dict (absent before lexalm 0.3: the rule starts without verdicts)."""
    verdicts = [] if saved is None else saved
    if (not isinstance(verdicts, (list, tuple)) or len(verdicts) not in (0, levels)
            or any(v not in ("", *VERDICTS) for v in verdicts)):  # fmt: skip
        raise ValueError(f"state dict 'verdicts' must give one of '', {VERDICTS} per level, got {verdicts!r:.120}")
    return tuple(verdicts)


def check_optimizer_groups(optimizer: torch.optim.Optimizer, saved: Mapping[str, Any]) -> None:
    """The checks of :meth:`torch.optim.Optimizer.load_state_dict` on the parameter groups, made before any write."""
    groups = saved.get("param_groups")
    ours = [len(g["params"]) for g in optimizer.param_groups]
    theirs = [len(g.get("params", ())) for g in groups] if isinstance(groups, list) and all(
        isinstance(g, Mapping) for g in groups) else None  # fmt: skip
    if theirs != ours:
        raise ValueError(f"state dict 'optimizer' has parameter groups of {theirs} parameters, this optimizer's have "
                         f"{ours}")  # fmt: skip


class Writer(NamedTuple):
    """Who writes a state dict: the ALM's class, its method's name and its base optimizer's class."""

    cls: str
    method: str
    optimizer: str

    def entries(self) -> dict[str, str]:
        """How a state dict records them."""
        return {"method": self.cls, "algorithm": self.method, "optimizer_class": self.optimizer}

    def mismatches(self, state: Mapping[str, Any]) -> list[str]:
        """What of them a state dict says otherwise (older ones, without a method's name or an optimizer's class:
        the method their class always had, and the optimizer unchecked)."""
        method = state.get("algorithm", "Stages" if state.get("method") == "StagedALM" else "IALM")
        optimizer = state.get("optimizer_class", self.optimizer)
        pairs = (("method", method, self.method), ("base optimizer", optimizer, self.optimizer))
        return [f"its {what} is {theirs!r}, this one's {ours!r}" for what, theirs, ours in pairs if theirs != ours]


def read(
    state_dict: object, writer: Writer, records: Callable[[int], Mapping[str, Mapping[str, Any]]]
) -> tuple[int, dict[str, Any]]:
    """A state dict's outer iteration and its body in the current format, checked against the ALM that loads it
    (``writer``) and its block records at that iteration (``records(i)``); writes nothing.

    Raises:
        ValueError: not a state dict of this class, method or base optimizer, an unknown format, a malformed
            counter, missing entries, or another problem (every difference named, :func:`mismatches`).
    """
    cls = writer.cls
    if not isinstance(state_dict, Mapping) or "format_version" not in state_dict:
        raise ValueError(f"not a {cls} state dict (no 'format_version')")
    if state_dict.get("method", cls) != cls:
        raise ValueError(f"the state dict was written by a {state_dict['method']}; this is a {cls}")
    version = state_dict["format_version"]
    if version not in (1, FORMAT_VERSION):
        raise ValueError(f"state dict format version {version!r}; this lexalm reads versions 1 and {FORMAT_VERSION}")
    try:
        i = nonnegative_int(state_dict.get("outer_iteration"), "state dict outer_iteration")
    except TypeError as err:
        raise ValueError(str(err)) from None
    ours = records(i)
    state = upgrade(state_dict, ours) if version == 1 else dict(state_dict)
    lacks = {"method", "optimizer", "blocks", "multipliers", "last_update"} - set(state)
    if lacks:
        raise ValueError(f"state dict lacks {sorted(lacks)}")
    if state["method"] != cls:
        raise ValueError(f"the state dict was written by a {state['method']}; this is a {cls}")
    other = writer.mismatches(state)
    if other:
        raise ValueError(f"the state dict was written by another {cls}: " + "; ".join(other))
    problems = mismatches(state["blocks"], ours)
    if problems:
        raise ValueError(f"the state dict is of another problem than this {cls}'s: " + "; ".join(problems))
    if not isinstance(state["multipliers"], Mapping) or not isinstance(state["optimizer"], Mapping):
        raise ValueError("state dict 'multipliers' and 'optimizer' must be mappings")
    return i, state


def dump_outer(outer: OuterState) -> dict[str, Any]:
    """The outer state's entries of a state dict (the counter besides)."""
    return {
        "last_update": {n: {"figures": s.values.clone(), "rows": s.rows} for n, s in outer.figures.items()},
        "history": [dump_history(h) for h in outer.history],
        "verdicts": list(outer.verdicts),
    }


def load_outer(
    state: Mapping[str, Any],
    i: int,
    blocks: Mapping[str, ConstraintBlock],
    levels: int,
    shapes: Mapping[str, tuple[int, ...] | None],
    device: torch.device,
) -> OuterState:
    """The outer state at outer iteration ``i`` from a state dict's entries, checked (:func:`load_figures`,
    :func:`load_history`, :func:`load_verdicts`)."""
    figures = load_figures(state["last_update"], blocks, shapes, device)
    return OuterState(i, figures, load_history(state.get("history"), levels, i), load_verdicts(state.get("verdicts"),
                                                                                                 levels))  # fmt: skip
