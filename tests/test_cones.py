"""Cones and sets: Moreau's decomposition, idempotence, nearest point (closed forms and brute force)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lexalm import cones

floats = st.floats(-10, 10, allow_nan=False, width=64)


def vectors(n_min=1, n_max=6):
    return st.lists(floats, min_size=n_min, max_size=n_max).map(lambda v: torch.tensor(v, dtype=torch.float64))


CONES = [cones.Zero(), cones.Nonpositive(), cones.Nonnegative(), cones.SecondOrder()]


def in_cone(cone, y, tol=1e-9):
    if isinstance(cone, cones.Zero):
        return bool((y.abs() <= tol).all())
    if isinstance(cone, cones.Nonpositive):
        return bool((y <= tol).all())
    if isinstance(cone, cones.Nonnegative):
        return bool((y >= -tol).all())
    return bool(y[..., 1:].norm(dim=-1) <= y[..., 0] + tol)


def polar_member(cone, y, samples):
    """y in K° iff <y, x> <= 0 for every x of K: checked on points of K."""
    return all(float(y @ x) <= 1e-7 * (1 + y.norm() * x.norm()) for x in samples)


@pytest.mark.parametrize("cone", CONES, ids=repr)
@settings(max_examples=200, deadline=None)
@given(z=vectors(2, 6))
def test_moreau_decomposition(cone, z):
    p, q = cone.project(z), cone.project_polar(z)
    assert torch.allclose(p + q, z, atol=1e-9)
    assert abs(float(p @ q)) <= 1e-9 * (1 + float(z @ z))
    assert in_cone(cone, p)
    # q lies in the polar: nonpositive inner product with points of K
    samples = [
        cone.project(torch.randn(z.shape, generator=torch.Generator().manual_seed(s), dtype=torch.float64) * 5)
        for s in range(20)
    ]
    assert polar_member(cone, q, samples)


@pytest.mark.parametrize(
    "cone",
    [
        *CONES,
        cones.Box(-1.0, 2.0),
        cones.Box(torch.tensor([-1.0, 0.0], dtype=torch.float64), torch.tensor([0.5, 3.0], dtype=torch.float64)),
    ],
    ids=repr,
)
@settings(max_examples=200, deadline=None)
@given(z=vectors(2, 2))
def test_a_projection_is_the_nearest_point_of_the_set(cone, z):
    p = cone.project(z)
    assert torch.allclose(cone.project(p), p, atol=1e-12)
    # nearest point: no point of the set (projections of random points) is closer
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        y = cone.project(torch.randn(2, generator=g, dtype=torch.float64) * 6)
        assert float((z - p).norm()) <= float((z - y).norm()) + 1e-9
    assert torch.allclose(cone.displacement(z), z - p)


def test_second_order_closed_form_cases():
    soc = cones.SecondOrder()
    inside = torch.tensor([2.0, 1.0, -1.0])
    assert torch.equal(soc.project(inside), inside)
    polar_side = torch.tensor([-3.0, 1.0, 1.0])  # ||x|| = sqrt 2 <= 3 = -t
    assert torch.equal(soc.project(polar_side), torch.zeros(3))
    z = torch.tensor([0.0, 3.0, 4.0])  # ||x|| = 5: ((0 + 5)/2) * (1, x/5)
    assert torch.allclose(soc.project(z), torch.tensor([2.5, 1.5, 2.0]))
    # batched rows and a zero x
    batch = torch.stack([z, torch.tensor([1.0, 0.0, 0.0]), torch.tensor([-1.0, 0.0, 0.0])])
    assert torch.allclose(soc.project(batch), torch.stack([torch.tensor([2.5, 1.5, 2.0]), batch[1], torch.zeros(3)]))
    # distance of a ball written as a cone: (rho, y) with ||y|| = r > rho is (r - rho)/sqrt 2 away
    assert math.isclose(float(soc.violation(torch.tensor([[0.5, 3.0, 4.0]]))[0]), 4.5 / math.sqrt(2), rel_tol=1e-6)


def test_second_order_gradient_is_finite_at_zero_x():
    z = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], requires_grad=True)
    cones.SecondOrder().project_polar(z).square().sum().backward()
    assert torch.isfinite(z.grad).all()


def test_elementwise_sets_match_their_closed_forms():
    z = torch.tensor([[-2.0, 3.0], [0.5, -0.5]])
    assert torch.equal(cones.Nonpositive().project(z), torch.tensor([[-2.0, 0.0], [0.0, -0.5]]))
    assert torch.equal(cones.Nonnegative().project_polar(z), torch.tensor([[-2.0, 0.0], [0.0, -0.5]]))
    assert torch.equal(cones.Zero().project(z), torch.zeros(2, 2))
    assert torch.allclose(cones.Nonpositive().violation(z), torch.tensor([3.0, 0.5]))
    assert torch.allclose(cones.Zero().violation(z), torch.tensor([math.hypot(2, 3), math.hypot(0.5, 0.5)]))
    box = cones.Box(torch.tensor([0.0, -1.0]), 1.0)  # tensor and scalar bounds
    assert torch.equal(box.project(z), torch.tensor([[0.0, 1.0], [0.5, -0.5]]))
    assert torch.allclose(box.violation(z), torch.tensor([math.hypot(2, 2), 0.0]))


def test_shape_checks():
    with pytest.raises(ValueError, match="trailing dim"):
        cones.SecondOrder().check_shape((5, 1))
    with pytest.raises(ValueError, match="last 1 dim"):
        cones.SecondOrder().check_shape(())
    with pytest.raises(ValueError, match="lower <= upper"):
        cones.Box(1.0, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        cones.Box(float("nan"), 0.0)
    with pytest.raises(ValueError, match="does not broadcast"):
        cones.Box(torch.zeros(3), 1.0).check_shape((10, 2))
    cones.Box(torch.zeros(2), 1.0).check_shape((10, 2))


def test_box_bounds_per_row_for_a_batch_of_problems():
    """Bounds of the full residual's shape: one box per row (a batch of problems); rows by index are refused."""
    lo, up = -torch.arange(3.0).unsqueeze(1).expand(3, 2), torch.arange(3.0).unsqueeze(1).expand(3, 2)
    box = cones.Box(lo, up)
    box.check_shape((3, 2))
    z = torch.full((3, 2), 5.0)
    assert box.project(z).tolist() == [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]
    assert box.violation(z).tolist() == pytest.approx([5 * 2**0.5, 4 * 2**0.5, 3 * 2**0.5])
    with pytest.raises(ValueError, match=r"per row.*full residual"):
        box.project(z[:2])
    with pytest.raises(ValueError, match="does not broadcast"):
        box.check_shape((4, 2))
    from lexalm import IALM, ConstraintBlock, HierarchicalALM

    alm = HierarchicalALM(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1),
                          [ConstraintBlock("b", box, shape=(3, 2), penalty=1.0, reduction="sum")],
                              method=IALM())  # fmt: skip
    alm.update_multipliers({"b": z})
    assert alm.multipliers("b").tolist() == [[-5.0, -5.0], [-4.0, -4.0], [-3.0, -3.0]]
    with pytest.raises(ValueError, match="row to row"):
        alm.update_multipliers({"b": (z[:2], torch.tensor([2, 0]))})  # a permutation would misalign the boxes
