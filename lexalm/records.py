r"""Records: frozen dataclasses written as plain values and read back, checked, by their type hints.

A method's state is a frozen record (:mod:`lexalm.method`) of bools, ints, floats, strings, ``None``, tensors,
tuples, mappings (str or int keys), frozensets and nested records. :func:`dump` writes one as plain values that
``torch.load(..., weights_only=True)`` reads: a record as a dict of its fields, tuples and frozensets as lists
(a frozenset sorted), tensors cloned. :func:`load` reads such values back into the record, driven by its type
hints (:func:`typing.get_type_hints`):

- every value's type is checked (a bool is not an int; an int is read as a float where a float is wanted);
- every float, and every floating tensor, is finite, unless its field is marked :data:`NONFINITE`;
- tensors go where the state lives: the tables' device (``context.device``); :data:`HOST`: the CPU;
  :data:`PARAMETERS`: a tuple of one copy per parameter of the optimizer, each beside its parameter and in its
  dtype; :data:`BLOCKS`: a mapping of per-block tables by block name, each cast to its block's dtype
  (``context.dtypes``), as :meth:`torch.optim.Optimizer.load_state_dict` casts state;
- a record may define ``validate(self, context)`` for what its types cannot say (a stage within the levels, a
  mask shaped as a block's rows); it raises :class:`Invalid`, naming the field.

Errors are ``ValueError``\s naming the path from the root given, e.g. ``state dict method_state.progress.grad_max
must be a float, got 'x'``. A marker applies to everything below the field it annotates
(``Annotated[float | None, NONFINITE]``). :func:`to` moves a record's tensors to another device (not the host's
nor the parameters' copies), so that no record needs a ``to`` of its own.

Example:
    >>> import torch
    >>> from dataclasses import dataclass
    >>> from lexalm import records
    >>> @dataclass(frozen=True)
    ... class Seen:
    ...     count: int
    ...     last: float | None = None
    >>> records.dump(Seen(3, 0.5))
    {'count': 3, 'last': 0.5}
    >>> where = records.Where(torch.device("cpu"))
    >>> records.load(Seen, {"count": 3, "last": None}, "state", where)
    Seen(count=3, last=None)
    >>> records.load(Seen, {"count": True, "last": None}, "state", where)
    Traceback (most recent call last):
    ...
    ValueError: state.count must be an int, got True
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Protocol, TypeVar, Union, get_args, get_origin, get_type_hints

import torch
from torch import Tensor

__all__ = ["BLOCKS", "HOST", "NONFINITE", "PARAMETERS", "Context", "Invalid", "Marker", "Where", "dump", "load", "to"]

R = TypeVar("R")


class Marker:
    """A mark on a field's type (``Annotated[T, MARK]``): how :func:`load` and :func:`to` treat the values below."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return self.name


NONFINITE = Marker("NONFINITE")
"""Floats and floating tensors that may be ``inf`` or ``nan`` (say why where the field is declared)."""
HOST = Marker("HOST")
"""Tensors kept on the CPU (read on the host: masks, say)."""
BLOCKS = Marker("BLOCKS")
"""A mapping by block name of that block's floating tables: on the tables' device, in the block's dtype."""
PARAMETERS = Marker("PARAMETERS")
"""A tuple of copies of the optimizer's parameters, one per parameter, each shaped as it, beside it, in its dtype."""


class Context(Protocol):
    """What :func:`load` places tensors by (a record's ``validate`` may read more of its context)."""

    @property
    def device(self) -> torch.device: ...  # where the tables live

    @property
    def dtypes(self) -> Mapping[str, torch.dtype]: ...  # each block's dtype, by name (:data:`BLOCKS`)

    @property
    def parameters(self) -> Sequence[Tensor]: ...  # the optimizer's parameters, in order (:data:`PARAMETERS`)


@dataclass(frozen=True)
class Where:
    """A plain :class:`Context`: a device, the blocks' dtypes and the parameters."""

    device: torch.device
    dtypes: Mapping[str, torch.dtype] = field(default_factory=dict)
    parameters: Sequence[Tensor] = ()


class Invalid(ValueError):
    """What a record's ``validate`` raises: the field that is wrong (a path below the record, ``""``: the record
    itself) and what is wrong with it; :func:`load` names the whole path."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field} {message}" if field else message)
        self.field, self.message = field, message


# ---------------------------------------------------------------------------------------------------- dump
def dump(value: Any) -> Any:
    """A record (or any value of the kinds a record holds) as plain values: dicts, lists, numbers, strings,
    ``None`` and cloned tensors."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: dump(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Tensor):
        return value.detach().clone()
    if isinstance(value, Mapping):
        return {k: dump(v) for k, v in value.items()}
    if isinstance(value, (set, frozenset)):
        return sorted(dump(v) for v in value)
    if isinstance(value, (list, tuple)):
        return [dump(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"a record cannot hold a {type(value).__name__} ({value!r:.80})")


# ---------------------------------------------------------------------------------------------------- load
def load(cls: type[R], data: object, path: str, context: Context) -> R:
    """The record of type ``cls`` (a frozen dataclass, or ``type(None)``) that :func:`dump` wrote as ``data``,
    checked and placed by ``cls``'s type hints (see the module text); new tensors, ``data`` is not changed.

    Raises:
        ValueError: naming the path (``path``, then the fields and keys below it) and what is wrong.
    """
    return _value(cls, data, path, frozenset(), context)


def _value(tp: Any, v: object, path: str, marks: frozenset[Marker], ctx: Context) -> Any:
    origin, args = get_origin(tp), get_args(tp)
    if origin is Annotated:
        return _value(args[0], v, path, marks | {m for m in args[1:] if isinstance(m, Marker)}, ctx)
    if origin in (Union, types.UnionType):
        return _union(args, v, path, marks, ctx)
    if tp is None or tp is type(None):
        if v is not None:
            raise ValueError(f"{path} must be None, got {v!r:.80}")
        return None
    if dataclasses.is_dataclass(tp):
        return _record(tp, v, path, ctx)
    if origin is Literal:
        if not any(type(v) is type(a) and v == a for a in args):
            raise ValueError(f"{path} must be one of {', '.join(map(repr, args))}, got {v!r:.80}")
        return v
    if tp in (bool, int, float, str):
        return _scalar(tp, v, path, marks)
    if tp is Tensor:
        return _tensor(v, path, marks, ctx)
    if origin is tuple:
        return _tuple(args, v, path, marks, ctx)
    if origin in (Mapping, dict):
        return _mapping(args, v, path, marks, ctx)
    if origin is frozenset:
        if not isinstance(v, (list, tuple, set, frozenset)):
            raise ValueError(f"{path} must be a list, got {v!r:.80}")
        return frozenset(_value(args[0], x, f"{path}[{k}]", marks, ctx) for k, x in enumerate(v))
    raise TypeError(f"{path}: a record's field cannot be of type {tp!r}")


def _union(args: tuple[Any, ...], v: object, path: str, marks: frozenset[Marker], ctx: Context) -> Any:
    options = [a for a in args if a is not type(None)]
    if v is None and len(options) < len(args):
        return None
    if len(options) == 1:
        return _value(options[0], v, path, marks, ctx)
    for option in options:  # (the first that reads it)
        try:
            return _value(option, v, path, marks, ctx)
        except ValueError:
            continue
    raise ValueError(f"{path} must be one of {' | '.join(getattr(a, '__name__', repr(a)) for a in args)}, got "
                     f"{v!r:.80}")  # fmt: skip


def _scalar(tp: type, v: object, path: str, marks: frozenset[Marker]) -> object:
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{path} must be a float, got {v!r:.80}")
        v = float(v)
        if NONFINITE not in marks and not math.isfinite(v):
            raise ValueError(f"{path} must be finite, got {v!r}")
        return v
    if type(v) is not tp and not (tp is int and isinstance(v, int) and not isinstance(v, bool)):
        raise ValueError(f"{path} must be {'an' if tp is int else 'a'} {tp.__name__}, got {v!r:.80}")
    return v


def _tensor(
    v: object, path: str, marks: frozenset[Marker], ctx: Context, dtype: torch.dtype | None = None,
    beside: Tensor | None = None,
) -> Tensor:  # fmt: skip
    """A tensor checked (finite if floating, unless marked) and copied to its place: the CPU (:data:`HOST`),
    ``beside`` a parameter (its device, its dtype), or the tables' device (``dtype``: a block's, for floating
    ones)."""
    if not isinstance(v, Tensor) or v.device.type == "meta":
        raise ValueError(f"{path} must be a tensor with data, got {v!r:.80}")
    if v.is_floating_point() and NONFINITE not in marks and not bool(torch.isfinite(v).all()):
        raise ValueError(f"{path} must be finite (it holds NaN or Inf)")
    v = v.detach()
    if HOST in marks:
        return v.cpu().clone()
    if beside is not None:
        return v.to(beside.device, beside.dtype).clone()
    return v.to(ctx.device, dtype if dtype is not None and v.is_floating_point() else v.dtype).clone()


def _tuple(args: tuple[Any, ...], v: object, path: str, marks: frozenset[Marker], ctx: Context) -> tuple:
    if not isinstance(v, (list, tuple)):
        raise ValueError(f"{path} must be a list, got {v!r:.80}")
    if PARAMETERS in marks:
        params = list(ctx.parameters)
        if len(v) != len(params) or any(not isinstance(t, Tensor) or t.shape != p.shape for t, p in zip(v, params)):
            raise ValueError(f"{path} must be {len(params)} tensors shaped as the optimizer's parameters")
        return tuple(_tensor(t, f"{path}[{k}]", marks, ctx, beside=p) for k, (t, p) in enumerate(zip(v, params)))
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_value(args[0], x, f"{path}[{k}]", marks, ctx) for k, x in enumerate(v))
    if len(v) != len(args):
        raise ValueError(f"{path} must be a list of {len(args)}, got {v!r:.80}")
    return tuple(_value(a, x, f"{path}[{k}]", marks, ctx) for k, (a, x) in enumerate(zip(args, v)))


def _mapping(args: tuple[Any, ...], v: object, path: str, marks: frozenset[Marker], ctx: Context) -> dict:
    if not isinstance(v, Mapping):
        raise ValueError(f"{path} must be a mapping, got {v!r:.80}")
    key_type, value_type = args
    out = {}
    for k, x in v.items():
        if isinstance(k, bool) or not isinstance(k, key_type):
            raise ValueError(f"{path} must have {key_type.__name__} keys, got {k!r:.80}")
        at = f"{path}[{k!r}]"
        if BLOCKS not in marks:
            out[k] = _value(value_type, x, at, marks, ctx)
        elif k not in ctx.dtypes:
            raise ValueError(f"{at}: {k!r} is not a block (blocks {sorted(ctx.dtypes)})")
        elif not isinstance(x, Tensor) or not x.is_floating_point():
            raise ValueError(f"{at} must be a floating-point tensor (a table of block {k!r}), got {x!r:.80}")
        else:
            out[k] = _tensor(x, at, marks, ctx, dtype=ctx.dtypes[k])
    return out


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls, include_extras=True)


def _record(cls: type[R], v: object, path: str, ctx: Context) -> R:
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    if not isinstance(v, Mapping):
        raise ValueError(f"{path} must be a mapping of {cls.__name__}'s fields {names}, got {v!r:.80}")
    lacks, unknown = [n for n in names if n not in v], [k for k in v if k not in names]
    if lacks or unknown:
        said = (f"; it lacks {lacks}" if lacks else "") + (f"; it has no field {unknown}" if unknown else "")
        raise ValueError(f"{path} must give {cls.__name__}'s fields {names}{said}")
    hints = _hints(cls)
    record = cls(**{n: _value(hints[n], v[n], f"{path}.{n}", frozenset(), ctx) for n in names})
    validate = getattr(record, "validate", None)
    if validate is not None:
        try:
            validate(ctx)
        except Invalid as err:
            raise ValueError(f"{path}.{err.field} {err.message}" if err.field else f"{path} {err.message}") from None
    return record


# ---------------------------------------------------------------------------------------------------- to
def to(record: R, device: torch.device) -> R:
    """``record`` with every tensor on ``device``, but those marked :data:`HOST` or :data:`PARAMETERS` (a new
    record; tensors already there are kept)."""
    return _moved(type(record), record, device, frozenset())


def _moved(tp: Any, v: Any, device: torch.device, marks: frozenset[Marker]) -> Any:
    origin, args = get_origin(tp), get_args(tp)
    if origin is Annotated:
        return _moved(args[0], v, device, marks | {m for m in args[1:] if isinstance(m, Marker)})
    if v is None:
        return None
    if origin in (Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        return _moved(options[0] if len(options) == 1 else type(v), v, device, marks)
    if dataclasses.is_dataclass(tp):
        hints = _hints(tp)
        return dataclasses.replace(v, **{f.name: _moved(hints[f.name], getattr(v, f.name), device, frozenset())
                                         for f in dataclasses.fields(tp)})  # fmt: skip
    if isinstance(v, Tensor):
        return v if HOST in marks or PARAMETERS in marks else v.to(device)
    if origin is tuple:
        each = [args[0]] * len(v) if len(args) == 2 and args[1] is Ellipsis else args
        return tuple(_moved(a, x, device, marks) for a, x in zip(each, v))
    if origin in (Mapping, dict):
        return {k: _moved(args[1], x, device, marks) for k, x in v.items()}
    return v  # scalars, strings, frozensets of them
