"""The methods an ALM can run (:mod:`lexalm.method` is the seam they plug into).

- :class:`~lexalm.methods.ialm.IALM`: the paper's Algorithm 1;
- :class:`~lexalm.methods.stages.Stages`: the lexicographic answer level by level through frozen shifts
  (:class:`~lexalm.StagedALM`'s; its state records in :mod:`lexalm.methods.stage_state`, the evidence rules it shares
  in :mod:`lexalm.methods.evidence`);
- :class:`~lexalm.methods.ladder.Ladder`: every level in force, each weighted for itself, infeasibility certified
  (:mod:`lexalm.methods.certificate`) and shifted away: the default's inexact regime;
- :class:`~lexalm.methods.shift.ShiftAware`: the default.
"""

from .ialm import IALM
from .ladder import Ladder
from .shift import ShiftAware, ShiftState
from .stages import Stages

__all__ = ["IALM", "Ladder", "ShiftAware", "ShiftState", "Stages"]
