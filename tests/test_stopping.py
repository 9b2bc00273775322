"""The inner-loop stopping rule: its error schedule against Hypothesis 1, its certificate on a quadratic."""

import math

import pytest
import torch

from lexalm.stopping import InnerStop, grad_sq_norm, inner_tolerance


def test_error_schedule_satisfies_hypothesis_1_for_constant_penalties():
    """With gamma_i = 1 the items of Hypothesis 1: sum eps and sum eps_k^2 k converge fast (their tails between 10^5
    and 10^6 terms are tiny); sum eps_k k = sum 1/(k ln^2 k) converges slowly, its tail from n on bounded by the
    integral 1/ln(n); eps_{k+1} (k+1) = O(1/sqrt(k+1)); sum gamma = infinity holds for constant penalties."""
    n1, n2 = 100_000, 1_000_000
    eps = torch.tensor([inner_tolerance(k) for k in range(n2)], dtype=torch.float64)
    k = torch.arange(n2, dtype=torch.float64)
    for terms in (eps, eps.square() * k):
        assert float(terms[n1:].sum()) < 1e-6 * float(terms[:n1].sum())
    assert float((eps * k)[n1:].sum()) <= 1 / math.log(n1 + 1) - 1 / math.log(n2 + 1)
    rate = (k + 1).pow(1.5) * eps  # eps_{k+1} (k+1) sqrt(k+1) must stay bounded
    assert float(rate[1000:].max()) <= float(rate[:1000].max())
    assert inner_tolerance(3, scale=5.0) == pytest.approx(5.0 / (4 * math.log(5)) ** 2)


def test_the_test_certifies_the_value_gap_on_a_strongly_convex_quadratic():
    """L(x) = mu/2 ||x||^2: the gap L - min L is exactly ||grad||^2 / (2 mu); the rule says True iff gap <= eps_i."""
    mu = 3.0
    x = torch.zeros(4, requires_grad=True)
    stop = InnerStop([x], strong_convexity=mu, scale=0.5)
    for i in (0, 5, 50):
        eps = inner_tolerance(i, 0.5)
        for gap in (0.5 * eps, 0.99 * eps, 1.01 * eps, 10 * eps):
            with torch.no_grad():
                x.copy_(torch.full((4,), math.sqrt(2 * gap / mu / 4)))
            x.grad = None
            (0.5 * mu * x.square().sum()).backward()
            true_gap = float(0.5 * mu * x.detach().square().sum())
            assert true_gap == pytest.approx(gap, rel=1e-5)
            assert stop(i) == (gap <= eps)


def test_grad_sq_norm_counts_only_existing_gradients_without_overflow():
    a, b = torch.ones(2, requires_grad=True), torch.ones(3, requires_grad=True)
    a.grad = torch.tensor([3.0, 4.0])
    assert float(grad_sq_norm([a, b])) == 25.0
    h = torch.zeros(1, dtype=torch.float16, requires_grad=True)
    h.grad = torch.tensor([300.0], dtype=torch.float16)  # 300^2 overflows float16
    assert float(grad_sq_norm([h])) == 90000.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="non-negative int"):
        inner_tolerance(-1)
    with pytest.raises(ValueError, match="strong_convexity"):
        InnerStop([], strong_convexity=0.0)
