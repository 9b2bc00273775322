"""The outer update of 320,000 indexed multipliers (two blocks) against a bare tensor expression of the same math."""

import pytest
import torch

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones

N = 320_000


def residuals():
    g = torch.Generator().manual_seed(0)
    return torch.randn(N, generator=g), torch.randn(N // 16, generator=g)


def lexalm_update(default: bool = False):
    """The paper's method (the bare expression's math), or with ``default`` lexalm's default (its open level's
    update: multipliers, shift estimates and the calm window's bookkeeping)."""
    x = torch.zeros(1, requires_grad=True)
    ped = 15.0 if not default else None
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("acc", cones.Nonpositive(), priority=1, shape=(N,)),
        ConstraintBlock("ped", cones.Nonpositive(), priority=0, penalty=ped, shape=(N // 16,)),
    ], check_schedules=False, **({} if default else {"method": IALM()}))  # fmt: skip
    acc, ped = residuals()
    idx_acc, idx_ped = torch.arange(N), torch.arange(N // 16)

    def update():
        alm.update_multipliers({"acc": (acc, idx_acc), "ped": (ped, idx_ped)})

    return update


def bare_update():
    """Validation (finite, index range, duplicates) and the update, inline, without staging; the rows written by
    ``scatter_``, as lexalm writes one-value rows (about 3 x faster than ``index_copy_``: test_row_write)."""
    lam_acc, lam_ped = torch.zeros(N), torch.zeros(N // 16)
    acc, ped = residuals()
    idx_acc, idx_ped = torch.arange(N), torch.arange(N // 16)
    g_acc, g_ped = 5.0, 15.0

    def one(lam, c, idx, gamma):
        assert bool(torch.isfinite(c).all())
        lo, hi = torch.aminmax(idx)
        assert int(lo) >= 0 and int(hi) < lam.shape[0]
        assert int(torch.bincount(idx, minlength=lam.shape[0]).amax()) <= 1
        old = lam[idx]
        z = c - old / gamma
        lam.scatter_(0, idx, -gamma * z.clamp(min=0))

    def update():
        one(lam_acc, acc, idx_acc, g_acc)
        one(lam_ped, ped, idx_ped, g_ped)

    return update


@pytest.mark.parametrize("impl", ["bare", "lexalm", "lexalm default"])
def test_outer_update(benchmark, impl):
    step = {"bare": bare_update, "lexalm": lexalm_update, "lexalm default": lambda: lexalm_update(True)}[impl]()
    benchmark.group = "outer update, 320k + 20k indexed rows"
    benchmark(step)


# ---------------------------------------------------------------- a chunked update: a chunk costs its own rows
CHUNK, CHUNKS = 1000, 1000


def chunked_update(table_rows: int | None):
    """1000 chunks of 1000 rows into a table of ``table_rows`` rows (``None``: one dense update of 1e6 rows)."""
    n = table_rows or CHUNK * CHUNKS
    x = torch.zeros(1, requires_grad=True)
    alm = HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
        ConstraintBlock("r", cones.Nonpositive(), shape=(n,), penalty=1.0)],
        check_schedules=False, method=IALM())  # fmt: skip
    g = torch.Generator().manual_seed(0)
    values, rows = torch.randn(CHUNK * CHUNKS, generator=g), torch.randperm(n, generator=g)[: CHUNK * CHUNKS]

    def dense():
        alm.update_multipliers({"r": values})

    def chunked():
        with alm.outer_update() as u:
            for k in range(CHUNKS):
                at = slice(k * CHUNK, (k + 1) * CHUNK)
                u.add({"r": (values[at], rows[at])})

    return dense if table_rows is None else chunked


@pytest.mark.parametrize("impl", ["dense", "chunked, 1e6-row table", "chunked, 1e7-row table"])
def test_chunked_update(benchmark, impl):
    rows = {"dense": None, "chunked, 1e6-row table": 10**6, "chunked, 1e7-row table": 10**7}[impl]
    benchmark.group = "1e6 rows: one dense update, or 1000 chunks of 1000"
    benchmark.pedantic(chunked_update(rows), rounds=3 if rows else 10, iterations=1)


# ---------------------------------------------------------------- a table's rows written: index_copy_ or scatter_
@pytest.mark.parametrize("impl", ["index_copy_", "scatter_"])
def test_row_write(benchmark, impl):
    """320,000 one-value rows of a table written in a random order: the two ways of ``lexalm.multipliers.put_rows``."""
    g = torch.Generator().manual_seed(0)
    table, rows, index = torch.zeros(N), torch.randn(N, generator=g), torch.randperm(N, generator=g)
    write = {
        "index_copy_": lambda: table.index_copy_(0, index, rows),
        "scatter_": lambda: table.scatter_(0, index, rows),
    }
    benchmark.group = "320k one-value rows written"
    benchmark(write[impl])
