"""The stationarity certificate's pure math against hand-computed values (lexalm.methods.certificate)."""

import math

import pytest
import torch

from lexalm.methods.certificate import LARGE, flat_grad, nnls_residual, ratio


def test_nnls_residual_projects_onto_the_cone_of_the_columns_not_their_span():
    g = torch.tensor([3.0, 4.0])
    assert math.isclose(nnls_residual(g, [torch.tensor([-1.0, 0.0])]), 4.0)  # alpha = 3 cancels x
    assert math.isclose(nnls_residual(g, [torch.tensor([1.0, 0.0])]), 5.0)  # the wrong sign: alpha = 0
    assert math.isclose(nnls_residual(g, [torch.tensor([-1.0, 0.0]), torch.tensor([0.0, -2.0])]), 0.0, abs_tol=1e-12)
    assert math.isclose(nnls_residual(g, []), 5.0)


def test_nnls_residual_matches_a_brute_force_over_the_active_sets():
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        A, g = torch.randn(6, 3, generator=gen, dtype=torch.float64), torch.randn(6, generator=gen, dtype=torch.float64)
        best = float(g.norm())
        for mask in range(1, 8):  # every active set: the unconstrained least squares on it, kept if alpha >= 0
            cols = [j for j in range(3) if mask >> j & 1]
            alpha = torch.linalg.lstsq(A[:, cols], -g).solution
            if (alpha >= -1e-12).all():
                best = min(best, float((g + A[:, cols] @ alpha).norm()))
        assert math.isclose(nnls_residual(g, list(A.T), sweeps=2000), best, rel_tol=1e-6, abs_tol=1e-9)


def test_ratio_is_large_without_displacement_and_scale_free():
    assert ratio(torch.ones(3), 0.0, []) == LARGE
    assert math.isclose(ratio(torch.tensor([3.0, 4.0]), 25.0, []), 1.0)
    assert math.isclose(ratio(torch.tensor([30.0, 40.0]), 2500.0, []), 1.0)


def test_flat_grad_fills_unused_parameters_with_zeros_and_keeps_the_graph():
    a, b = torch.tensor([1.0, 2.0], requires_grad=True), torch.tensor(3.0, requires_grad=True)
    y = (a * a).sum()
    assert flat_grad(y, [a, b]).tolist() == [2.0, 4.0, 0.0]
    assert flat_grad(y, [a]).tolist() == [2.0, 4.0]  # the graph is still there


def test_a_row_probed_twice_keeps_its_newest_push_once():
    """Full-batch Lagrangians give the same rows at every probe: the kept pushes must not be copies of one row."""
    from lexalm.methods.certificate import Probe, Pushes

    def pushes(value: float) -> Pushes:
        return Pushes(torch.tensor([[value], [0.0]]), torch.tensor([0]), torch.tensor([False]), torch.tensor([1.0]),
                      torch.tensor([7]))  # fmt: skip

    probe = Probe().add({}, [pushes(1.0)], 2, 8).add({}, [pushes(2.0)], 2, 8)
    assert probe.columns.tolist() == [[2.0], [0.0]] and probe.keys.tolist() == [7]


def test_hutchinson_signs_have_no_pattern_between_neighbouring_rows():
    """Each row's sign is a hash of its number: about half of neighbouring rows differ (an alternating pattern, all
    of them, cancels smooth neighbouring rows' pushes and hides a stationary level)."""
    from lexalm.methods.ladder import _mixed  # (private: the signs have no public reader)

    for seed in (0, 5, 123):
        bits = _mixed(torch.arange(4000), seed) & 1
        assert 0.45 <= float(bits.float().mean()) <= 0.55
        assert 0.45 <= float((bits[1:] != bits[:-1]).float().mean()) <= 0.55


def _population(gen: torch.Generator, rows: int = 12, dims: int = 5) -> torch.Tensor:
    return torch.randn(rows, dims, generator=gen, dtype=torch.float64) + 0.5  # rows' pulls v_r, not centred


def _sample(v: torch.Tensor, idx: torch.Tensor, gen: torch.Generator):
    """A Lagrangian given rows ``idx`` of ``v``: its mean pull and Hutchinson vector (random signs)."""
    from lexalm.methods.certificate import Sample

    m, signs = idx.numel(), torch.randint(0, 2, (idx.numel(),), generator=gen).double() * 2 - 1
    return Sample(v[idx].mean(0), (signs[:, None] * v[idx]).sum(0) / m, m, m / v.shape[0])


def test_the_sampling_variance_of_a_minibatch_pull_matches_its_closed_form():
    """Uniform samples of m of N rows without replacement: the mean of T calls' pulls has variance
    (1 - m/N) / (m T) * S^2, S^2 = sum_r ||v_r - mean||^2 / (N - 1) (the finite-population formula); outside a
    column a, the same of the rows' components orthogonal to it. Each estimate averaged over 4000 draws is within 3%;
    the one used, their smaller, is below the truth (the safe side: less taken away) and not by much."""
    from lexalm.methods.certificate import sampling_variance

    gen = torch.Generator().manual_seed(0)
    v = _population(gen)
    N, m, T = v.shape[0], 4, 4
    a = torch.tensor([[1.0], [2.0], [0.0], [0.0], [-1.0]], dtype=torch.float64)
    q = torch.eye(5, dtype=torch.float64) - a @ a.T / float(a.square().sum())
    for active, proj in ((a[:, :0], torch.eye(5, dtype=torch.float64)), (a, q)):
        w = v @ proj
        truth = (1 - m / N) / (m * T) * float((w - w.mean(0)).square().sum()) / (N - 1)
        draws = [sampling_variance([_sample(v, torch.randperm(N, generator=gen)[:m], gen) for _ in range(T)],
                                   active, T) for _ in range(4000)]  # fmt: skip
        rows, spread, least = (sum(getattr(d, k) for d in draws) / len(draws) for k in ("rows", "spread", "least"))
        assert rows == pytest.approx(truth, rel=0.03) and spread == pytest.approx(truth, rel=0.03)
        assert 0.6 * truth <= least <= truth


def test_no_sampling_variance_where_the_same_rows_come_every_call_or_all_of_them():
    """The same rows at every call: their mean has no sampling variance (the calls' spread is 0, whatever the
    per-call formula says); all the level's rows: none at all."""
    from lexalm.methods.certificate import sampling_variance

    gen = torch.Generator().manual_seed(1)
    v, idx = _population(gen), torch.tensor([0, 3, 5])
    none = torch.zeros(5, 0, dtype=torch.float64)
    assert sampling_variance([_sample(v, idx, gen) for _ in range(4)], none, 4).least == 0.0
    assert sampling_variance([_sample(v, torch.arange(12), gen) for _ in range(4)], none, 4).least == 0.0
    assert sampling_variance([], none, 4).least == 0.0


def test_cone_fit_returns_the_residual_orthogonal_to_its_active_columns():
    from lexalm.methods.certificate import cone_fit

    residual, active = cone_fit(torch.tensor([3.0, 4.0]), [torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 1.0])])
    assert residual.tolist() == pytest.approx([0.0, 4.0]) and active.tolist() == [[-1.0], [0.0]]


def _probe(pulls: list[torch.Tensor], noises: list[torch.Tensor], m: int, share: float):
    """A probe of one level (no level above) over calls each given ``m`` of its rows (a ``share`` of them), with
    each call's mean pull and Hutchinson vector."""
    from lexalm.methods.certificate import Probe, Sample

    probe = Probe()
    for g, u in zip(pulls, noises, strict=True):
        probe = probe.add({0: (g, float(u.square().sum()))}, [], g.numel(), 8, {0: Sample(g, u, m, share)})
    return probe.complete(1)


def test_one_minibatch_s_violated_row_is_no_evidence_of_stationarity():
    """A level violated on one row, given in one of 16 minibatches of 100 of its 2,000 rows: the variance estimate
    is that call's pull, so the debiased ratio was sqrt(f / T) = sqrt(0.05 / 16) = 0.056 however the row pulls,
    below eta = 0.1, and a feasible box under SGD was certified infeasible and shifted (benchmarks/practical.py,
    logistic-fair, sgd-lo, seed 0, at update 22). Now it is not read (LARGE); the same row in every call (a level
    pulled one way) reads 1, and 16 calls of 100 random rows each (the spread over many calls) are read."""
    from lexalm.methods.certificate import LARGE, sampling_variance

    g = torch.tensor([0.3, -0.4, 0.0], dtype=torch.float64) / 100  # one row's pull in the mean over 100 rows
    zero = torch.zeros(3, dtype=torch.float64)
    one = _probe([g] + [zero] * 15, [g] + [zero] * 15, 100, 0.05)
    assert float(one.kappas[0]) == LARGE
    assert sampling_variance(one.samples[0], torch.zeros(3, 0, dtype=torch.float64), 16).calls < 2
    every = _probe([g] * 16, [g] * 16, 100, 0.05)
    assert float(every.kappas[0]) == pytest.approx(1.0)
    gen = torch.Generator().manual_seed(2)
    v = torch.randn(2000, 3, generator=gen, dtype=torch.float64)
    v -= v.mean(0)  # the level's pull over all its rows: 0
    idx = [torch.randperm(2000, generator=gen)[:100] for _ in range(16)]
    signs = [torch.randint(0, 2, (100,), generator=gen).double() * 2 - 1 for _ in range(16)]
    flat = _probe([v[i].mean(0) for i in idx], [(s[:, None] * v[i]).sum(0) / 100 for i, s in zip(idx, signs)],
                  100, 0.05)  # fmt: skip
    assert sampling_variance(flat.samples[0], torch.zeros(3, 0, dtype=torch.float64), 16).calls > 4
    assert float(flat.kappas[0]) < 1.0
