"""
Coming from Cooper
==================

`Cooper <https://github.com/cooper-org/cooper>`_ is a library for Lagrangian
constrained optimization in PyTorch. Its concepts map to lexalm's as follows.

=======================================  ==========================================================
Cooper                                   lexalm
=======================================  ==========================================================
``ConstrainedMinimizationProblem``       your own loss and residual functions; no subclass needed
``Constraint`` (inequality / equality)   :class:`~lexalm.ConstraintBlock` with a cone: ``Nonpositive``, ``Zero``, or any
                                         ``Nonnegative``, ``SecondOrder``, ``Box``, your own ``ConvexSet``
``DenseMultiplier``                      a block given its full residual tensor
``IndexedMultiplier``                    a block given ``(rows, index)``
``AugmentedLagrangian`` formulation      the (hierarchical) augmented Lagrangian, always
penalty coefficient and updater          ``penalty=``: a float or any callable ``i -> gamma_i``
                                         (:mod:`lexalm.schedules`), per block
``CooperOptimizer`` (primal + dual)      :class:`~lexalm.HierarchicalALM` wrapping *your* optimizer; the dual step is
                                         the closed-form :meth:`~lexalm.HierarchicalALM.update_multipliers`
``cmp.compute_cmp_state``                :meth:`~lexalm.HierarchicalALM.lagrangian`
multiplier sign                          Cooper reports :math:`\\mu \\ge 0`; lexalm stores :math:`\\lambda = -\\mu`
=======================================  ==========================================================

What lexalm adds: **priorities** (blocks of equal priority form a level; the
limit is lexicographic), **infeasibility semantics** (the iterates converge to
the closest-feasible problem, with a report that says which level is
infeasible and by how much), **cones** beyond inequalities and equalities, and
staged, validated multiplier updates with checkpoints.

Below, the same two-constraint problem, flat (what a single-level Lagrangian
method converges to) and hierarchical.
"""

import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones


def solve(priorities):
    x = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([x], line_search_fn="strong_wolfe", max_iter=500, tolerance_grad=1e-12)
    alm = HierarchicalALM(opt, [
        ConstraintBlock("safety", cones.Nonpositive(), priority=priorities[0], shape=(1,), reduction="sum",
                        dtype=torch.float64),
        ConstraintBlock("wish", cones.Nonnegative(), priority=priorities[1], shape=(2,), reduction="sum",
                        dtype=torch.float64),
    ], check_schedules=False)  # fmt: skip

    def res(v):
        return {"safety": (v.sum() - 1).reshape(1), "wish": v - 1}

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian(0.5 * (x - 2).square().sum(), res(x))
        loss.backward()
        return loss

    for _ in range(200):
        alm.step(closure)
        alm.update_multipliers(res(x.detach()))
    return x.detach(), alm


for label, prio in (("flat (one level)", (0, 0)), ("hierarchical", (0, 1))):
    x, alm = solve(prio)
    print(f"{label}: x = {[round(v, 4) for v in x.tolist()]}, safety residual x0 + x1 - 1 = {float(x.sum() - 1):.2e}")
    print(alm.report())
