"""The old import path of :mod:`lexalm.methods.shift`."""

from .methods.shift import ShiftAware, ShiftState, unit

__all__ = ["ShiftAware", "ShiftState", "unit"]
