"""Workers for test_distributed.py: a small problem with one dense and one indexed block, under DDP (gloo)."""

from __future__ import annotations

import datetime
import traceback

import torch
import torch.distributed as dist
from torch import nn

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones

N, D, OUTER, INNER = 40, 3, 4, 25


def data():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(N, D, generator=g, dtype=torch.float64)
    y = x @ torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64) + 1.0
    return x, y


def train(
    rows: torch.Tensor, ddp: bool, cap_shape: int = N, outer: int = OUTER, inner: int = INNER, default: bool = False
) -> dict:
    """Train on ``rows`` of the data (the paper's method with constant penalties, or with ``default`` lexalm's
    default method and no penalty given); returns parameters, multipliers and the last report's figures."""
    torch.manual_seed(0)
    model = nn.Linear(D, 1).double()
    net = nn.parallel.DistributedDataParallel(model) if ddp else model
    penalties = (None, None) if default else (2.0, 1.0)
    alm = HierarchicalALM(torch.optim.SGD(net.parameters(), lr=0.05 if not default else 0.002), [
        ConstraintBlock("mean_pred", cones.Nonpositive(), priority=0, penalty=penalties[0], shape=(1,),
                        dtype=torch.float64),
        ConstraintBlock("cap", cones.Nonpositive(), priority=1, penalty=penalties[1], shape=(cap_shape,),
                        dtype=torch.float64),
    ], check_schedules=False, **({} if default else {"method": IALM()}))  # fmt: skip
    x, y = data()
    x, y = x[rows], y[rows]

    def residuals(pred):
        return {"mean_pred": (pred.mean() - 0.2).reshape(1), "cap": (pred - 0.5, rows)}

    for _ in range(outer):
        for _ in range(inner):
            pred = net(x).squeeze(-1)
            loss = alm.lagrangian((pred - y).square().mean(), residuals(pred))
            alm.zero_grad()
            loss.backward()
            alm.step()
        with torch.no_grad():
            pred = net(x).squeeze(-1)
        half = len(rows) // 2  # two chunks: the indexed rows in halves, the dense block with the first
        with alm.outer_update() as u:
            u.add({"mean_pred": (pred.mean() - 0.2).reshape(1), "cap": (pred[:half] - 0.5, rows[:half])})
            u.add({"cap": (pred[half:] - 0.5, rows[half:])})
    rep = alm.report()
    return {
        "params": torch.cat([p.detach().flatten() for p in model.parameters()]),
        "multipliers": {b.name: alm.multipliers(b.name) for b in alm.blocks},
        "report": rep.to_dict(),
        "state": alm.state_dict(),
    }


def worker(
    rank: int,
    world: int,
    port: int,
    out: str,
    mismatch: bool,
    outer: int = OUTER,
    inner: int = INNER,
    default: bool = False,
) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=60))  # fmt: skip
    try:
        rows = torch.arange(rank, N, world)  # equal shards
        result = train(rows, ddp=True, cap_shape=N + (rank if mismatch else 0), outer=outer, inner=inner,
                       default=default)  # fmt: skip
    except Exception as err:
        result = {"error": f"{type(err).__name__}: {err}", "trace": traceback.format_exc()}
    torch.save(result, f"{out}/rank{rank}.pt")
    dist.destroy_process_group()
