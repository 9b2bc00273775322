"""Both directions of a checkpoint of a :class:`~lexalm.HierarchicalALM`: what a state dict holds, and what must
match to load it.

A state dict (format 4, :func:`write`) carries the base optimizer's state, the multipliers, the outer state, and a
record of every block: its level (which blocks share one, in which order; not the priority numbers, of which only
the order matters), cone or set (type and parameters), reduction, shape (once known) and penalty at the saved outer
iteration, and who wrote it (the ALM's class, its method's name, the base optimizer's class). The method's part is
three entries: ``method_state``, its state record as :mod:`lexalm.records` writes it (``None``: it keeps none);
``method_settings``, its settings (``None``: it has none); ``method_tables``, its per-row tables by kind and block.

Loading (:func:`read`, then :func:`read_method`) compares the records with the loading ALM's and refuses any
difference, naming it: multipliers are only meaningful for the problem they were computed on (another cone flips
their sign, another level order or reduction changes their scale, another schedule changes the next inner loop),
and a method's state only under the settings it was gathered with. The dtype may differ (the tables are cast, as
:meth:`torch.optim.Optimizer.load_state_dict` casts state). Older formats are read through :func:`upgrade`: format
2 (the method's state in an entry of its own layout, ``"stages"`` or ``"shift_aware"``) and format 1
(lexalm 0.1.0: names, shapes and priorities only, checked as far as it can be).
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

import torch
from torch import Tensor

from . import records
from ._checks import caller_level, nonnegative_int
from .block import ConstraintBlock
from .cones import ConvexSet
from .report import RowStats
from .residuals import table_shape
from .state import OuterState
from .status import VERDICTS, Point
from .tables import Tables, Write
from .weights import table_rows

if TYPE_CHECKING:
    from .method import Method, View

__all__ = [
    "FORMAT_VERSION",
    "Loading",
    "Writer",
    "block_record",
    "caps_setting",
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
    "read_method",
    "upgrade",
    "write",
]

FORMAT_VERSION = 4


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
    """A state dict of an older format in format 4 (one of format 4: a shallow copy); writes nothing.

    Format 1 recorded per block only its shape and priority: the levels are derived from the priorities' order, the
    rest is taken from ``ours`` (this ALM's records) and cannot be checked. Format 2 kept the method's state in an
    entry of its own (:func:`_from_v2`). Format 3 had the default's inexact regime of one level at a time
    (:func:`_from_v3`).
    """
    state = dict(state_dict)
    if state.get("format_version") == 1:
        state = _from_v1(state, ours)
    if state.get("format_version") == 2:
        state = _from_v2(state)
    if state.get("format_version") == 3:
        state = _from_v3(state)
    return state


def _from_v1(state: dict[str, Any], ours: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Format 1 in format 2 (written by HierarchicalALM, or by StagedALM when it has a ``stages`` entry)."""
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
    state["format_version"] = 2
    return state


OLD_ENTRIES = {"Stages": "stages", "ShiftAware": "shift_aware"}
"""Format 2's entry of each method with a state (the paper's had none)."""
TABLE_KINDS = ("shifts", "estimates")  # the tables format 2 kept in those entries


def _from_v2(state: dict[str, Any]) -> dict[str, Any]:
    """Format 2 in format 3: the method's entry (``"stages"``: StagedState's fields, its evidence apart;
    ``"shift_aware"``: ShiftState's, its ``"stages"`` so) split into its state in :mod:`lexalm.records`' layout, its
    settings (none before lexalm 0.4) and its tables. What older entries lack takes the value a new stage starts with
    (no evidence before lexalm 0.2, no confirmed rows before 0.2.1, no window before 0.3, no pin, no boost);
    what is malformed is passed on for the records' reader to name. An entry missing is left missing (the
    reader refuses it)."""
    algorithm = state.get("algorithm", "Stages" if state.get("method") == "StagedALM" else "IALM")
    key = OLD_ENTRIES.get(algorithm)
    out = {k: v for k, v in state.items() if k not in OLD_ENTRIES.values()}
    out["format_version"] = 3
    if key is None:
        return {**out, "method_state": None, "method_settings": None, "method_tables": {}}
    entry = state.get(key)
    if not isinstance(entry, Mapping) or (key == "stages" and not {"stage", "stage_ends"} <= set(entry)):
        return out
    settings = entry.get("settings")
    if isinstance(settings, Mapping) and "max_stage_iterations" in settings:
        settings = {**settings, "max_stage_iterations": caps_setting(settings["max_stage_iterations"])}
    if key == "stages":
        saved: object = _staged_v2(entry)
    else:
        inner = entry.get("stages")
        saved = {"stages": _staged_v2(inner) if isinstance(inner, Mapping) else inner,
                 **{k: entry.get(k) for k in ("exact", "phase", "elastic", "hold", "start", "freezes")}}  # fmt: skip
    tables = {kind: entry[kind] for kind in TABLE_KINDS if kind in entry}
    return {**out, "method_state": saved, "method_settings": settings, "method_tables": tables}


OLD_INEXACT = (
    "this state dict was written by lexalm before 0.6 (format 2 or 3) in the middle of the default method's inexact "
    "regime, which then found the levels' least violations one level at a time; this lexalm's default holds every "
    "level at once and keeps other evidence, so the run cannot continue where it stopped. Load the model's weights "
    "and start the ALM afresh (its multipliers are rebuilt in a few outer updates), or finish the run with the lexalm "
    "that wrote it"
)


def _from_v3(state: dict[str, Any]) -> dict[str, Any]:
    """Format 3 in format 4: the default method's state (``ShiftAware``) of its old layout. In the exact regime it
    continues: the stages as they were, the inexact regime's evidence none (it is not used there again), its settings
    the exact regime's with the inexact regime's defaults, and no table of rows seen. In the inexact regime it is
    refused (:data:`OLD_INEXACT`). Anything else is format 4 already."""
    saved, settings = state.get("method_state"), state.get("method_settings")
    out = {**state, "format_version": FORMAT_VERSION}
    if state.get("algorithm") != "ShiftAware" or not isinstance(saved, Mapping) or "phase" not in saved:
        return out
    if saved.get("exact") is not True:
        raise ValueError(OLD_INEXACT)
    from .methods.ladder import Ladder  # (the methods import this module)

    ladder = {"levels": [], "freezes": []}
    out["method_state"] = {"stages": saved.get("stages"), "exact": True, "ladder": ladder,
                           "freezes": saved.get("freezes")}  # fmt: skip
    if isinstance(settings, Mapping):
        out["method_settings"] = {**{k: settings.get(k) for k in ("exact_penalty", "window", "rtol")},
                                  "inexact": records.dump(Ladder().settings())}  # fmt: skip
    tables = state.get("method_tables")
    if isinstance(tables, Mapping) and isinstance(tables.get("shifts"), Mapping):
        out["method_tables"] = {**tables, "seen": dict.fromkeys(tables["shifts"])}
    return out


def _staged_v2(entry: Mapping[str, Any]) -> dict[str, Any]:
    """A format-2 stage entry as :class:`~lexalm.methods.stage_state.StagedState`'s record."""
    ev = entry.get("evidence", {})
    progress = ev if not isinstance(ev, Mapping) else {
        "seen": ev.get("seen", {}), "confirmed": ev.get("confirmed", {}), "grad": ev.get("grad"),
        "grad_max": ev.get("grad_max", 0.0), "last_change": ev.get("last_change", math.inf),
        "warned": ev.get("warned", []), "window": entry.get("window", []),
        "missing": ev.get("missing", math.inf)}  # fmt: skip
    pin = entry.get("pin")
    if isinstance(pin, Mapping):
        pin = {"combination": pin.get("combination"), "scale": pin.get("scale"), "params": pin.get("params"),
               "moved": pin.get("moved"), "frozen": pin.get("frozen", False), "rises": pin.get("rises", 0)}  # fmt: skip
    capped = _int_keys(entry.get("capped", {}))
    if isinstance(capped, dict):
        capped = {k: {"change": v[0], "gradient_ratio": v[1]} if isinstance(v, (list, tuple)) and len(v) == 2 else v
                  for k, v in capped.items()}  # fmt: skip
    return {"stage": entry.get("stage"), "ends": entry.get("stage_ends"), "progress": progress, "capped": capped,
            "calm": _int_keys(entry.get("calm", {})), "pin": pin, "boost": entry.get("boost", 1.0)}  # fmt: skip


def _int_keys(saved: object) -> object:
    """Format 2's level numbers written as strings, as ints (anything else as it is)."""
    if not isinstance(saved, Mapping):
        return saved
    return {int(k) if isinstance(k, str) and k.lstrip("-").isdigit() else k: v for k, v in saved.items()}


def caps_setting(caps: object) -> object:
    """How settings record per-level caps (``max_stage_iterations``): a list as a list, one value where every level
    has the same (so that 9 and ``[9, 9]`` on two levels record alike)."""
    if isinstance(caps, (list, tuple)):
        return caps[0] if caps and all(c == caps[0] and type(c) is type(caps[0]) for c in caps) else list(caps)
    return caps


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
    """Who writes a state dict: the ALM's class, its method's name, its base optimizer's class and its tolerance (the
    status rule's and the default method's units: the statuses, evidence and penalties a run gathered are in it)."""

    cls: str
    method: str
    optimizer: str
    tol: float = 1e-3

    def entries(self) -> dict[str, Any]:
        """How a state dict records them."""
        return {"method": self.cls, "algorithm": self.method, "optimizer_class": self.optimizer,
                "feasibility_tol": self.tol}  # fmt: skip

    def mismatches(self, state: Mapping[str, Any]) -> list[str]:
        """What of them a state dict says otherwise (older ones, without a method's name, an optimizer's class or a
        tolerance: the method their class always had, the optimizer and the tolerance unchecked)."""
        method = state.get("algorithm", "Stages" if state.get("method") == "StagedALM" else "IALM")
        optimizer = state.get("optimizer_class", self.optimizer)
        tol = state.get("feasibility_tol", self.tol)
        pairs = (("method", method, self.method), ("base optimizer", optimizer, self.optimizer),
                 ("feasibility_tol", tol, self.tol))  # fmt: skip
        return [f"its {what} is {theirs!r}, this one's {ours!r}" for what, theirs, ours in pairs if theirs != ours]


def read(
    state_dict: object, writer: Writer, blocks: Callable[[int], Mapping[str, Mapping[str, Any]]]
) -> tuple[int, dict[str, Any]]:
    """A state dict's outer iteration and its body in the current format, checked against the ALM that loads it
    (``writer``) and its block records at that iteration (``blocks(i)``); writes nothing.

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
    if isinstance(version, bool) or version not in range(1, FORMAT_VERSION + 1):
        raise ValueError(f"state dict format version {version!r}; this lexalm reads versions 1 to {FORMAT_VERSION}")
    try:
        i = nonnegative_int(state_dict.get("outer_iteration"), "state dict outer_iteration")
    except TypeError as err:
        raise ValueError(str(err)) from None
    ours = blocks(i)
    state = upgrade(state_dict, ours)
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


def write(
    writer: Writer,
    outer: OuterState,
    optimizer: Mapping[str, Any],
    blocks: Mapping[str, Mapping[str, Any]],
    tables: Tables,
    method: Method[Any],
    state: Any,
) -> dict[str, Any]:
    """A state dict (format 3, see the module text): who wrote it, the outer counter, the base optimizer's state
    (``optimizer``), the block records (``blocks``), the multipliers, the outer state, and the method's state,
    settings and tables."""
    settings = method.settings()
    return {
        "format_version": FORMAT_VERSION,
        **writer.entries(),
        "outer_iteration": outer.iteration,
        "optimizer": optimizer,
        "blocks": blocks,
        "multipliers": tables.dump("multipliers"),
        **dump_outer(outer),
        "method_state": records.dump(state),
        "method_settings": None if settings is None else records.dump(dict(settings)),
        "method_tables": {kind: tables.dump(kind) for kind in method.tables},
    }


@dataclass(frozen=True)
class Loading:
    """What a method's saved state is read against: the context of :func:`lexalm.records.load` (tensors go to
    ``device``, per-block tables to their block's dtype, parameter copies beside ``parameters``), which a record's
    ``validate`` reads.

    Attributes:
        view: The loading ALM's view, its outer state the state dict's (:class:`~lexalm.method.View`).
        method: The loading ALM's method.
        shapes: The state dict's multipliers' shapes by block (``None``: not allocated), as checked.
        device: Where the tables live.
        dtypes: Each block's dtype.
        parameters: The base optimizer's parameters, in order.
    """

    view: View
    method: Method[Any]
    shapes: Mapping[str, tuple[int, ...] | None]
    device: torch.device
    dtypes: Mapping[str, torch.dtype]
    parameters: tuple[Tensor, ...]

    @classmethod
    def of(cls, view: View, method: Method[Any], shapes: Mapping[str, tuple[int, ...] | None]) -> Loading:
        dtypes = {n: b.dtype for n, b in view.problem.blocks.items()}
        return cls(view, method, dict(shapes), view.device, dtypes, tuple(view.parameters()))

    def table(self, name: str) -> tuple[int, ...] | None:
        """The internal shape (rows first) of block ``name``'s tables in the state dict (``None``: it has none)."""
        shape = self.shapes.get(name)
        return None if shape is None else table_shape(self.view.problem.blocks[name], shape)


def read_method(
    state: Mapping[str, Any], context: Loading, record: type, tables: Tables, cls: str
) -> tuple[Any, list[Write]]:
    """The method's state (a ``record``, as :mod:`lexalm.records` reads it) and its tables' loads, from a state dict
    in format 3 (``cls``: the loading ALM's class); writes nothing.

    Raises:
        ValueError: no complete method entry, other settings (each difference named), or a state or table that is
            malformed (its path named).
    """
    method, kinds = context.method, state.get("method_tables")
    if "method_state" not in state or not isinstance(kinds, Mapping) or not set(method.tables) <= set(kinds):
        raise ValueError(f"not a {cls} state dict (no complete method entry: 'method_state', and 'method_tables' "
                         f"with {list(method.tables)})")  # fmt: skip
    check_settings(method, state.get("method_settings"), cls)
    loaded = records.load(record, state["method_state"], "state dict method_state", context)
    checked = [(kind, tables.check(kind, kinds[kind])) for kind in method.tables]
    return loaded, [Write.load(kind, n, c) for kind, table in checked for n, c in table.items()]


def check_settings(method: Method[Any], saved: object, cls: str) -> None:
    """A state dict's settings against the method's: a difference is refused, naming each; none recorded (a state
    dict of lexalm before 0.4) is said, since it cannot be checked."""
    settings = method.settings()
    if settings is None:
        return
    ours = records.dump(dict(settings))
    if saved is None:
        warnings.warn(f"the {cls} state dict records no settings (written by an older lexalm): it continues under "
                      f"this {cls}'s settings, which cannot be checked against those it ran with", UserWarning,
                      stacklevel=caller_level())  # fmt: skip
        return
    if not isinstance(saved, Mapping) or set(saved) != set(ours):
        raise ValueError(f"state dict method_settings must give {sorted(ours)}, got {saved!r:.120}")
    differ = [f"{k} {saved[k]!r} there, {v!r} here" for k, v in ours.items()
              if isinstance(saved[k], Tensor) or saved[k] != v]  # fmt: skip
    if differ:
        raise ValueError(f"the state dict's {cls} ({method.name}) ran with other settings: " + "; ".join(differ)
                         + f" (its state was gathered under them; build the {cls} with the same)")  # fmt: skip
