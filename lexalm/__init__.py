"""lexalm: constrained learning with prioritized, possibly infeasible constraints.

The hierarchical inexact augmented Lagrangian method: constraint blocks get
priorities and their own penalty schedules; the iterates converge to the
lexicographic closest-feasible problem.
"""

from . import cones, functional, schedules
from .alm import HierarchicalALM, OuterUpdate, ScheduleWarning
from .block import ConstraintBlock
from .report import BlockReport, LevelReport, Report
from .staged import StagedALM

__version__ = "0.1.0"

__all__ = [
    "BlockReport",
    "ConstraintBlock",
    "HierarchicalALM",
    "LevelReport",
    "OuterUpdate",
    "Report",
    "ScheduleWarning",
    "StagedALM",
    "__version__",
    "cones",
    "functional",
    "schedules",
]
