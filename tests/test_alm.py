"""HierarchicalALM: the optimizer contract, indexed rows, chunked updates, checkpoints, reports, bad input."""

from __future__ import annotations

import copy
import io
import math
import warnings

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, ScheduleWarning, cones


def _shape_known(alm: HierarchicalALM, name: str) -> bool:
    try:
        alm.multipliers(name)
    except RuntimeError:  # "shape is not known yet"
        return False
    return True


def snapshot(alm: HierarchicalALM):
    return (
        alm.outer_iteration,
        {b.name: alm.multipliers(b.name) for b in alm.blocks if _shape_known(alm, b.name)},
        {b.name: alm.penalty(b.name) for b in alm.blocks},
        copy.deepcopy(alm.optimizer.state_dict()),
        str(alm.report()),
    )


def assert_same(a, b):
    assert a[0] == b[0] and a[2] == b[2] and a[4] == b[4]
    assert a[1].keys() == b[1].keys() and all(torch.equal(a[1][k], b[1][k]) for k in a[1])
    assert str(a[3]) == str(b[3])


def regression(n=40, seed=0, dtype=torch.float64):
    """A linear model with one indexed block (per-sample outputs <= 0.5) and one dense block (weight norm)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, 3, generator=g, dtype=dtype)
    y = X @ torch.tensor([1.0, -2.0, 0.5], dtype=dtype) + 0.1 * torch.randn(n, generator=g, dtype=dtype)
    model = torch.nn.Linear(3, 1, dtype=dtype)
    torch.nn.init.zeros_(model.weight), torch.nn.init.zeros_(model.bias)
    return X, y, model


def blocks(n, reduction="mean", dtype=torch.float64, **kw):
    return [
        ConstraintBlock("out", cones.Nonpositive(), priority=0, shape=(n,), reduction=reduction, dtype=dtype, **kw),
        ConstraintBlock("norm", cones.Nonpositive(), priority=1, shape=(1,), reduction=reduction, dtype=dtype),
    ]


def res(model, X, index=None):
    out = model(X).squeeze(-1) - 0.5
    norm = (model.weight.square().sum() - 1.0).reshape(1)
    return {"out": out if index is None else (out, index), "norm": norm}


def train(alm, model, X, y, outer, inner, batches=None):
    n = X.shape[0]
    for _ in range(outer):
        for k in range(inner):
            idx = None if batches is None else batches[k % len(batches)]
            Xb, yb = (X, y) if idx is None else (X[idx], y[idx])
            alm.zero_grad()
            loss = (model(Xb).squeeze(-1) - yb).square().mean()
            alm.lagrangian(loss, res(model, Xb, idx)).backward()
            alm.step()
        with torch.no_grad():
            alm.update_multipliers(res(model, X))
    return n


# ---------------------------------------------------------------- optimizer contract
def test_the_alm_works_as_a_torch_optimizer():
    X, y, model = regression()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    alm = HierarchicalALM(opt, blocks(40), method=IALM())
    assert isinstance(alm, torch.optim.Optimizer)
    assert alm.param_groups is opt.param_groups and alm.state is opt.state
    sched = torch.optim.lr_scheduler.StepLR(alm, step_size=1, gamma=0.5)
    train(alm, model, X, y, outer=1, inner=2)
    sched.step()
    assert opt.param_groups[0]["lr"] == 0.05
    extra = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    alm.add_param_group({"params": [extra]})
    assert len(opt.param_groups) == 2
    with pytest.raises(TypeError, match=r"torch\.optim\.Optimizer"):
        HierarchicalALM(model, blocks(40), method=IALM())
    with pytest.raises(TypeError, match="already"):
        HierarchicalALM(alm, blocks(40), method=IALM())


def test_lbfgs_closure_returns_the_lagrangian():
    x = torch.tensor([3.0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([x], line_search_fn="strong_wolfe", max_iter=100)
    alm = HierarchicalALM(
        opt, [ConstraintBlock("c", cones.Nonpositive(), shape=(1,), penalty=10.0, dtype=torch.float64)], method=IALM()
    )

    def closure():
        alm.zero_grad()
        loss = alm.lagrangian((x - 3).square().sum(), {"c": x - 1})
        loss.backward()
        return loss

    assert torch.is_tensor(alm.step(closure))
    # minimizer of (x-3)^2 + 5 max(x-1, 0)^2: 2(x-3) + 10(x-1) = 0 -> x = 4/3
    assert math.isclose(float(x.detach()), 4 / 3, rel_tol=1e-9)


# ---------------------------------------------------------------- the math through the shell
def test_update_matches_algorithm_one_by_hand():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1),
        [ConstraintBlock("a", cones.Nonpositive(), shape=(2,), penalty=lambda i: 2.0 / (i + 1), reduction="sum")],
        method=IALM(),
    )
    alm.update_multipliers({"a": torch.tensor([1.0, -3.0])})
    # z = c - 0 = (1, -3); lam = -2 * max(z, 0) = (-2, 0)
    assert torch.equal(alm.multipliers("a"), torch.tensor([-2.0, 0.0]))
    assert alm.outer_iteration == 1 and alm.penalty("a") == 1.0
    alm.update_multipliers({"a": torch.tensor([0.5, 0.0])})
    # gamma_1 = 1: z = (0.5 + 2, 0) -> lam = -(2.5, 0)
    assert torch.equal(alm.multipliers("a"), torch.tensor([-2.5, 0.0]))
    # lagrangian value at c = (1, 0) with gamma_2 = 2/3: z = c - lam/gamma = (4.75, 0), p = P_K(z) = 0,
    # (gamma/2)||c - p||^2 - <lam, c - p> = 1/3 + 2.5  (= (gamma/2)||d||^2 - ||lam||^2/(2 gamma))
    val = alm.lagrangian(torch.tensor(0.0), {"a": torch.tensor([1.0, 0.0])})
    assert math.isclose(float(val), 1 / 3 + 2.5, rel_tol=1e-6)


def test_indexed_rows_equal_dense():
    X, y, model = regression()
    model2 = copy.deepcopy(model)
    alm = HierarchicalALM(torch.optim.SGD(model.parameters(), lr=0.05), blocks(40), method=IALM())
    alm2 = HierarchicalALM(torch.optim.SGD(model2.parameters(), lr=0.05), blocks(40), method=IALM())
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(1))
    for _ in range(3):
        for _ in range(20):
            for a, m, idx in ((alm, model, None), (alm2, model2, perm)):
                a.zero_grad()
                Xb, yb = (X, y) if idx is None else (X[idx], y[idx])
                loss = (m(Xb).squeeze(-1) - yb).square().mean()
                a.lagrangian(loss, res(m, Xb, idx)).backward()
                a.step()
        with torch.no_grad():
            alm.update_multipliers(res(model, X))
            alm2.update_multipliers(res(model2, X[perm], perm))
    for p, q in zip(model.parameters(), model2.parameters()):
        assert torch.allclose(p, q, atol=1e-12)
    assert torch.allclose(alm.multipliers("out"), alm2.multipliers("out"), atol=1e-12)
    assert alm.multipliers("out").abs().sum() > 0


def test_chunked_update_equals_one_full_update():
    X, y, model = regression()
    alm = HierarchicalALM(torch.optim.SGD(model.parameters(), lr=0.05), blocks(40), method=IALM())
    train(alm, model, X, y, outer=2, inner=10)
    other = HierarchicalALM(torch.optim.SGD(model.parameters(), lr=0.05), blocks(40), method=IALM())
    other.load_state_dict(alm.state_dict())
    with torch.no_grad():
        alm.update_multipliers(res(model, X))
        full = res(model, X)
        with other.outer_update() as upd:
            for chunk in torch.arange(40).flip(0).split(7):
                upd.add({"out": (full["out"][chunk], chunk)})
            upd.add({"norm": full["norm"]})
    assert other.outer_iteration == alm.outer_iteration == 3
    for name in ("out", "norm"):
        assert torch.equal(other.multipliers(name), alm.multipliers(name))
    ra, rb = alm.report(), other.report()
    for name in ("out", "norm"):
        a, b = ra.block(name), rb.block(name)
        assert a.rows == b.rows
        for f in ("violation_norm", "violation_max", "shift_norm", "shift_max", "multiplier_norm"):
            assert math.isclose(getattr(a, f), getattr(b, f), rel_tol=1e-12, abs_tol=1e-15)


def test_rows_not_given_keep_their_multipliers():
    alm = HierarchicalALM(
        torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1),
        [ConstraintBlock("r", cones.Nonpositive(), shape=(4,), penalty=1.0, reduction="sum")],
        method=IALM(),
    )
    alm.update_multipliers({"r": torch.tensor([1.0, 1.0, 1.0, 1.0])})
    alm.update_multipliers({"r": (torch.tensor([3.0]), torch.tensor([2]))})
    assert torch.equal(alm.multipliers("r"), torch.tensor([-1.0, -1.0, -4.0, -1.0]))
    empty = (torch.zeros(0), torch.zeros(0, dtype=torch.long))
    before = alm.multipliers("r")
    alm.update_multipliers({"r": empty})
    assert torch.equal(alm.multipliers("r"), before) and alm.outer_iteration == 3
    obj = torch.tensor(2.0)
    assert torch.equal(alm.lagrangian(obj, {"r": empty}), obj)


def test_mean_equals_sum_with_penalty_over_n():
    n = 40
    X, y, m1 = regression(n)
    m2 = copy.deepcopy(m1)
    gamma = 3.0
    a1 = HierarchicalALM(
        torch.optim.SGD(m1.parameters(), lr=0.05),
        [ConstraintBlock("out", cones.Nonpositive(), shape=(n,), penalty=gamma, dtype=torch.float64)],
        method=IALM(),
    )
    a2 = HierarchicalALM(
        torch.optim.SGD(m2.parameters(), lr=0.05),
        [
            ConstraintBlock(
                "out", cones.Nonpositive(), shape=(n,), penalty=gamma / n, reduction="sum", dtype=torch.float64
            )
        ],
        method=IALM(),
    )
    for _ in range(4):
        for _ in range(25):
            for a, m in ((a1, m1), (a2, m2)):
                a.zero_grad()
                out = m(X).squeeze(-1)
                a.lagrangian((out - y).square().mean(), {"out": out - 0.5}).backward()
                a.step()
        with torch.no_grad():
            a1.update_multipliers({"out": m1(X).squeeze(-1) - 0.5})
            a2.update_multipliers({"out": m2(X).squeeze(-1) - 0.5})
    for p, q in zip(m1.parameters(), m2.parameters()):
        assert torch.allclose(p, q, atol=1e-10)
    assert torch.allclose(a1.multipliers("out"), n * a2.multipliers("out"), atol=1e-10)


def test_dtypes_low_precision_residuals_are_upcast():
    x = torch.zeros(3, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), shape=(3,))], method=IALM())
    r = (x + 1).to(torch.bfloat16)
    term = alm.lagrangian(torch.tensor(0.0), {"a": r})
    assert term.dtype == torch.float32
    term.backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    alm.update_multipliers({"a": torch.ones(3, dtype=torch.float16)})
    assert alm.multipliers("a").dtype == torch.float32
    b = ConstraintBlock("b", cones.Zero(), dtype=torch.float64)
    assert b.dtype == torch.float64


def test_a_block_s_shape_is_taken_from_its_first_full_residual():
    x = torch.zeros(2, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1),
        [
            ConstraintBlock("soc", cones.SecondOrder(), penalty=1.0, reduction="sum"),
            ConstraintBlock("s", cones.Nonpositive(), penalty=1.0, reduction="sum"),
        ],
        method=IALM(),
    )
    alm.update_multipliers({"soc": torch.tensor([0.0, 3.0, 4.0]), "s": torch.tensor(2.0)})
    assert alm.multipliers("soc").shape == (3,) and alm.multipliers("s").shape == ()
    # -gamma * P_polar(z) = P_K(-z) for the self-dual cone: (2.5, -1.5, -2)
    assert torch.allclose(alm.multipliers("soc"), torch.tensor([2.5, -1.5, -2.0]))
    assert float(alm.multipliers("s")) == -2.0
    with pytest.raises(ValueError, match="shape"):
        alm.update_multipliers({"soc": torch.zeros(4), "s": torch.tensor(0.0)})
    with pytest.raises(ValueError, match="trailing dim"):  # the cone does not fit the first residual
        HierarchicalALM(
            torch.optim.SGD([x], lr=0.1), [ConstraintBlock("c", cones.SecondOrder())], method=IALM()
        ).lagrangian(torch.tensor(0.0), {"c": torch.zeros(5, 1)})
    with pytest.raises(ValueError, match="no row dim"):
        alm.lagrangian(torch.tensor(0.0), {"soc": (torch.zeros(1, 3), torch.tensor([0])), "s": torch.tensor(0.0)})


def test_initial_multipliers_are_checked_before_use():
    x = torch.zeros(1, requires_grad=True)
    blk = [ConstraintBlock("a", cones.Nonpositive(), shape=(2,), penalty=1.0, reduction="sum")]
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1), blk, multipliers={"a": torch.tensor([-1.0, 0.0])}, method=IALM()
    )
    assert torch.equal(alm.multipliers("a"), torch.tensor([-1.0, 0.0]))
    with pytest.raises(ValueError, match="-K°"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), blk, multipliers={"a": torch.tensor([1.0, 0.0])}, method=IALM())
    with pytest.raises(ValueError, match="shape"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), blk, multipliers={"a": torch.zeros(3)}, method=IALM())


# ---------------------------------------------------------------- checkpoints
def make_mlp_run(seed=0):
    torch.manual_seed(seed)
    X = torch.randn(64, 4)
    y = torch.sin(X.sum(1))
    model = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    alm = HierarchicalALM(
        opt,
        [
            ConstraintBlock("out", cones.Nonpositive(), priority=0, shape=(64,)),
            ConstraintBlock("acc", cones.Box(-0.3, 0.3), priority=1, shape=(64,)),
        ],
        method=IALM(),
    )
    return X, y, model, alm


def run_mlp(X, y, model, alm, outer, seed):
    g = torch.Generator().manual_seed(seed)
    for _ in range(outer):
        for _ in range(5):
            idx = torch.randperm(64, generator=g)[:16]
            out = model(X[idx]).squeeze(-1)
            alm.zero_grad()
            alm.lagrangian((out - y[idx]).square().mean(), {"out": (out - 0.8, idx), "acc": (out, idx)}).backward()
            alm.step()
        with torch.no_grad():
            out = model(X).squeeze(-1)
            alm.update_multipliers({"out": out - 0.8, "acc": out})


def test_checkpoint_resume_is_bitwise_identical():
    X, y, model, alm = make_mlp_run()
    run_mlp(X, y, model, alm, 3, seed=1)
    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "alm": alm.state_dict()}, buf)
    run_mlp(X, y, model, alm, 3, seed=2)

    _, _, model2, alm2 = make_mlp_run(seed=123)  # different init: everything must come from the checkpoint
    buf.seek(0)
    ckpt = torch.load(buf, weights_only=True)
    model2.load_state_dict(ckpt["model"])
    alm2.load_state_dict(ckpt["alm"])
    assert alm2.outer_iteration == 3
    run_mlp(X, y, model2, alm2, 3, seed=2)
    for p, q in zip(model.parameters(), model2.parameters()):
        assert torch.equal(p, q)
    for name in ("out", "acc"):
        assert torch.equal(alm.multipliers(name), alm2.multipliers(name))
    assert alm.outer_iteration == alm2.outer_iteration == 6
    assert str(alm.report()) == str(alm2.report())


def test_bad_state_dicts_change_nothing():
    X, y, model, alm = make_mlp_run()
    run_mlp(X, y, model, alm, 1, seed=1)
    good = alm.state_dict()
    before = snapshot(alm)
    bad_version = {**good, "format_version": 99}
    other_names = {**good, "multipliers": {"out": good["multipliers"]["out"], "x": good["multipliers"]["acc"]}}
    other_shape = {**good, "multipliers": {**good["multipliers"], "acc": torch.zeros(10)}}
    nan = {**good, "multipliers": {**good["multipliers"], "acc": torch.full((64,), float("nan"))}}
    bad_opt = {**good, "optimizer": {"state": {}, "param_groups": []}}
    for sd, msg in (
        (bad_version, "version"),
        (other_names, "blocks"),
        (other_shape, "shape"),
        (nan, "NaN"),
        (bad_opt, "parameter groups"),
        ({}, "format_version"),
    ):
        with pytest.raises(ValueError, match=msg):
            alm.load_state_dict(sd)
        assert_same(snapshot(alm), before)


# ---------------------------------------------------------------- bad input leaves state unchanged
@pytest.fixture
def primed():
    X, y, model = regression()
    alm = HierarchicalALM(torch.optim.SGD(model.parameters(), lr=0.05), blocks(40), method=IALM())
    train(alm, model, X, y, outer=2, inner=5)
    return alm, model, X


def full(model, X):
    with torch.no_grad():
        return res(model, X)


BAD = {
    "unknown": (lambda r: {**r, "nope": r["norm"]}, KeyError, "unknown block"),
    "missing": (lambda r: {"out": r["out"]}, KeyError, "missing block"),
    "shape": (lambda r: {**r, "out": r["out"][:-1]}, ValueError, r"'out'.*shape \(39,\)"),
    "nan": (
        lambda r: {**r, "out": r["out"].clone().index_fill_(0, torch.tensor([3]), float("nan"))},
        ValueError,
        "'out'.*NaN or Inf.*row 3",
    ),
    "inf": (lambda r: {**r, "norm": torch.tensor([math.inf], dtype=torch.float64)}, ValueError, "'norm'.*NaN"),
    "out of range": (lambda r: {**r, "out": (r["out"][:2], torch.tensor([0, 40]))}, ValueError, "out of range"),
    "negative": (lambda r: {**r, "out": (r["out"][:2], torch.tensor([-1, 0]))}, ValueError, "out of range"),
    "duplicate": (lambda r: {**r, "out": (r["out"][:2], torch.tensor([5, 5]))}, ValueError, "duplicates.*row 5"),
    "index dtype": (lambda r: {**r, "out": (r["out"][:2], torch.tensor([0.0, 1.0]))}, TypeError, "int64"),
    "index length": (lambda r: {**r, "out": (r["out"][:3], torch.tensor([0, 1]))}, ValueError, r"expected \(2,\)"),
    "index 2-D": (lambda r: {**r, "out": (r["out"][:2], torch.tensor([[0, 1]]))}, TypeError, "1-D"),
    "int residual": (lambda r: {**r, "norm": torch.tensor([1])}, TypeError, "floating"),
    "device": (lambda r: {**r, "out": torch.empty(40, device="meta", dtype=torch.float64)}, ValueError, "meta"),
    "not a mapping": (lambda r: [r["out"]], TypeError, "mapping"),
    "triple": (lambda r: {**r, "out": (r["out"], torch.arange(40), 1)}, TypeError, "pair"),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_residuals_are_refused_before_any_write(primed, case):
    alm, model, X = primed
    mutate, err, msg = BAD[case]
    before = snapshot(alm)
    with pytest.raises(err, match=msg):
        alm.update_multipliers(mutate(full(model, X)))
    assert_same(snapshot(alm), before)
    if case not in ("nan", "inf", "out of range", "negative", "duplicate"):  # value errors: update only
        with pytest.raises(err, match=msg):
            alm.lagrangian(torch.tensor(0.0), mutate(full(model, X)))
    with pytest.raises(err, match=msg):
        alm.report(mutate(full(model, X)))
    assert_same(snapshot(alm), before)


def test_opt_in_value_check_in_lagrangian(primed):
    alm, model, X = primed
    r = full(model, X)
    r["out"] = r["out"].clone()
    r["out"][0] = float("nan")
    alm.lagrangian(torch.tensor(0.0), r)  # no check by default: no host sync in the hot path
    alm.check_values = True
    with pytest.raises(ValueError, match="NaN"):
        alm.lagrangian(torch.tensor(0.0), r)


def test_bad_schedule_value_raises_before_anything_is_written():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1),
        [ConstraintBlock("a", cones.Zero(), shape=(1,), penalty=lambda i: 1.0 if i < 2 else -1.0)],
        check_schedules=False,
        method=IALM(),
    )
    alm.update_multipliers({"a": torch.ones(1)})
    before = snapshot(alm)
    with pytest.raises(ValueError, match=r"block 'a'.*-1.0.*i=2"):
        alm.update_multipliers({"a": torch.ones(1)})
    assert_same(snapshot(alm), before)
    with pytest.raises(ValueError, match="i=0"):
        HierarchicalALM(
            torch.optim.SGD([x], lr=0.1),
            [ConstraintBlock("a", cones.Zero(), penalty=lambda i: 0.0)],
            check_schedules=False,
            method=IALM(),
        )


def test_chunked_update_errors_write_nothing(primed):
    alm, model, X = primed
    r = full(model, X)
    before = snapshot(alm)
    with pytest.raises(KeyError, match="never given"), alm.outer_update() as upd:
        upd.add({"out": r["out"]})
    assert_same(snapshot(alm), before)
    with pytest.raises(ValueError, match="row 3 was already given"), alm.outer_update() as upd:
        upd.add({"out": (r["out"][:5], torch.arange(5)), "norm": r["norm"]})
        upd.add({"out": (r["out"][3:8], torch.arange(3, 8))})
    assert_same(snapshot(alm), before)
    with pytest.raises(ValueError, match="already given"), alm.outer_update() as upd:
        upd.add({"norm": r["norm"], "out": r["out"]})
        upd.add({"norm": r["norm"]})
    assert_same(snapshot(alm), before)
    with pytest.raises(ValueError, match="NaN"), alm.outer_update() as upd:
        upd.add({"norm": r["norm"], "out": (r["out"][:5], torch.arange(5))})
        upd.add({"out": (torch.full((5,), math.nan, dtype=torch.float64), torch.arange(5, 10))})
    assert_same(snapshot(alm), before)
    with pytest.raises(RuntimeError, match="closed"):
        upd.add({"norm": r["norm"]})


def test_bad_declarations():
    with pytest.raises(ValueError, match="trailing dim"):
        ConstraintBlock("s", cones.SecondOrder(), shape=(10, 1))
    with pytest.raises(ValueError, match=r"'p'.*positive"):
        ConstraintBlock("p", cones.Zero(), penalty=0.0)
    with pytest.raises(ValueError, match="reduction"):
        ConstraintBlock("r", cones.Zero(), reduction="avg")
    with pytest.raises(TypeError, match="cone"):
        ConstraintBlock("c", "nonpositive")
    with pytest.raises(ValueError, match="name"):
        ConstraintBlock("", cones.Zero())
    x = torch.zeros(1, requires_grad=True)
    with pytest.raises(ValueError, match="unique"):
        HierarchicalALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero())] * 2, method=IALM())


def test_schedule_warnings():
    x = torch.zeros(1, requires_grad=True)
    with pytest.warns(ScheduleWarning, match="not falling"):
        HierarchicalALM(
            torch.optim.SGD([x], lr=0.1),
            [
                ConstraintBlock("a", cones.Zero(), priority=0, penalty=15.0),
                ConstraintBlock("b", cones.Zero(), priority=1, penalty=15.0),
            ],
            method=IALM(),
        )
    with pytest.warns(ScheduleWarning, match="bounded"):
        HierarchicalALM(
            torch.optim.SGD([x], lr=0.1),
            [ConstraintBlock("a", cones.Zero(), penalty=lambda i: 10 / (i + 1) ** 2)],
            method=IALM(),
        )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        HierarchicalALM(
            torch.optim.SGD([x], lr=0.1),
            [
                ConstraintBlock("a", cones.Zero(), priority=0),
                ConstraintBlock("b", cones.Zero(), priority=3),
                ConstraintBlock("c", cones.Zero(), priority=7),
            ],
            method=IALM(),
        )


def test_default_penalties_per_level():
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1),
        [
            ConstraintBlock("a", cones.Zero(), priority=5),
            ConstraintBlock("b", cones.Zero(), priority=-1),
            ConstraintBlock("c", cones.Zero(), priority=5),
            ConstraintBlock("d", cones.Zero(), priority=9),
        ],
        method=IALM(),
    )
    assert alm.levels == [["b"], ["a", "c"], ["d"]]
    assert [alm.level_of(n) for n in "abcd"] == [1, 0, 1, 2]
    with pytest.raises(KeyError, match="unknown block"):
        alm.level_of("z")
    assert [alm.penalty(n) for n in "bacd"] == [15.0, 15.0, 15.0, 5.0]
    for _ in range(3):
        alm.update_multipliers({n: torch.zeros(1) for n in "abcd"})
    # 15 (i+1)^4 | 15 (i+1)^2 | 5/(i+1) at i = 3 (one row each: no row factor)
    assert [alm.penalty(n) for n in "bacd"] == [15.0 * 4**4, 15.0 * 4**2, 15.0 * 4**2, 1.25]


# ---------------------------------------------------------------- reports
def test_a_report_on_given_residuals_changes_nothing():
    X, y, model, alm = make_mlp_run()
    assert [lv.status for lv in alm.report()] == ["unknown", "unknown"]
    fresh = alm.report().to_dict()  # before, an unknown level's flags were all 0, "unknown" had none
    assert fresh["level0/unknown"] == 1.0 and fresh["level0/feasible"] == fresh["level0/not_settled"] == 0.0
    run_mlp(X, y, model, alm, 2, seed=1)
    before = snapshot(alm)
    with torch.no_grad():
        out = model(X[:10]).squeeze(-1)
    rep = alm.report({"out": (out - 0.8, torch.arange(10)), "acc": (out, torch.arange(10))})
    assert rep.source == "residuals" and rep.block("out").rows == 10
    assert_same(snapshot(alm), before)
    flat = alm.report().to_dict()
    assert {"level0/out/violation_max", "level1/acc/multiplier_norm", "level1/infeasible"} <= set(flat)
    assert all(isinstance(v, float) for v in flat.values())
    assert alm.to("cpu") is alm


def long_run_problem(outer: int):
    """x in R: high level x <= 1, low level x >= 2 (infeasible), objective (x - 5)^2 / 2; float32.

    The inner problem is solved exactly: the augmented Lagrangian is a convex
    piecewise quadratic in x, so its minimizer is the stationary point of one of
    its four pieces, the one of least value.
    """
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(
        torch.optim.SGD([x], lr=0.1),
        [
            ConstraintBlock("high", cones.Nonpositive(), priority=0, shape=(1,), reduction="sum"),
            ConstraintBlock("low", cones.Nonnegative(), priority=1, shape=(1,), reduction="sum"),
        ],
        check_schedules=False,
        method=IALM(),
    )
    for _ in range(outer):
        g0, g1 = alm.penalty("high"), alm.penalty("low")
        t0 = 1.0 + float(alm.multipliers("high")) / g0  # piece where x - 1 - lam0/g0 > 0
        t1 = 2.0 + float(alm.multipliers("low")) / g1  # piece where x - 2 - lam1/g1 < 0

        def L(v, g0=g0, g1=g1, t0=t0, t1=t1):
            return 0.5 * (v - 5) ** 2 + 0.5 * g0 * max(v - t0, 0) ** 2 + 0.5 * g1 * min(v - t1, 0) ** 2

        cands = [(5 + a * g0 * t0 + b * g1 * t1) / (1 + a * g0 + b * g1) for a in (0, 1) for b in (0, 1)]
        xv = min(cands, key=L)
        alm.update_multipliers({"high": torch.tensor([xv - 1.0]), "low": torch.tensor([xv - 2.0])})
    return alm, xv


def test_long_infeasible_run_stays_finite_with_right_statuses():
    """10,000 outer iterations in float32 (penalty 1.5e9 on top at the end, multipliers -50.6 and 46.6). (100,000
    before: at 10-25 ms per update, the status rule's fits included, that one test took most of the suite's time.)"""
    alm, xv = long_run_problem(10_000)
    rep = alm.report()
    assert all(math.isfinite(v) for v in rep.to_dict().values())
    assert [lv.status for lv in rep] == ["feasible", "infeasible"]
    assert abs(rep.levels[1].shift_norm - 1.0) < 1e-3  # the low level misses x >= 2 by 1 at x = 1
    assert abs(xv - 1.0) < 1e-4
