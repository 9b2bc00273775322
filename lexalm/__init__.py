"""lexalm: constrained learning with prioritized, possibly infeasible constraints.

The hierarchical inexact augmented Lagrangian method: constraint blocks get
priorities and their own penalty schedules; the iterates converge to the
lexicographic closest-feasible problem.
"""

from . import cones, functional, method, methods, schedules
from .alm import HierarchicalALM
from .batch import Batch, BatchReport, BatchUpdate
from .block import ConstraintBlock
from .methods import IALM, Ladder, ShiftAware
from .report import BlockReport, LevelReport, Report
from .schedules import ScheduleWarning
from .staged import StagedALM
from .update import OuterUpdate
from .watch import UnstableStepWarning

__version__ = "0.1.0"

__all__ = [
    "IALM",
    "Batch",
    "BatchReport",
    "BatchUpdate",
    "BlockReport",
    "ConstraintBlock",
    "HierarchicalALM",
    "Ladder",
    "LevelReport",
    "OuterUpdate",
    "Report",
    "ScheduleWarning",
    "ShiftAware",
    "StagedALM",
    "UnstableStepWarning",
    "__version__",
    "cones",
    "functional",
    "method",
    "methods",
    "schedules",
]
