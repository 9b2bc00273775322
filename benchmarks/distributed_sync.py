"""What an outer update costs across ranks: 320,000 indexed rows, each rank updating its own shard.

``torchrun --nproc_per_node 2 benchmarks/distributed_sync.py`` (CPU, gloo; ``make bench-dist``). Compares, side
by side in one run, the two ways to give every rank the full updated table:

- ``all_reduce`` (what lexalm does, :meth:`lexalm.distributed.Sync.share_rows`): every rank writes its rows' changes
  into a zero table and one all-reduce sums them, plus an all-reduce of an int32 row count (duplicates across ranks);
- ``all_gather``: every rank gathers the others' (index, value) pairs (padded to the largest shard) and writes them.

Also the whole ``HierarchicalALM.update_multipliers`` with and without the process group, and the bytes each
rank sends per outer update (the ring all-reduce of n bytes sends 2 n (W - 1) / W; a gather of k bytes per rank
sends k (W - 1)). Medians of 20 repetitions.
"""

from __future__ import annotations

import statistics
import time

import torch
import torch.distributed as dist

from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones
from lexalm.distributed import Sync

ROWS, REPS = 320_000, 20


def timed(fn) -> float:
    times = []
    for _ in range(REPS + 2):
        dist.barrier()
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times[2:])


def main() -> None:
    dist.init_process_group("gloo")
    torch.set_num_threads(1)
    rank, world = dist.get_rank(), dist.get_world_size()
    sync = Sync()
    table = torch.zeros(ROWS)
    index = torch.arange(rank, ROWS, world)
    new = torch.randn(index.numel())

    def gather() -> torch.Tensor:
        sizes = [torch.zeros(1, dtype=torch.long) for _ in range(world)]
        dist.all_gather(sizes, torch.tensor([index.numel()]))
        k = int(max(s for s in sizes))
        pad_i = torch.full((k,), -1, dtype=torch.long)
        pad_v = torch.zeros(k)
        pad_i[: index.numel()], pad_v[: new.numel()] = index, new
        all_i, all_v = [torch.empty_like(pad_i) for _ in range(world)], [torch.empty_like(pad_v) for _ in range(world)]
        dist.all_gather(all_i, pad_i)
        dist.all_gather(all_v, pad_v)
        out = table.clone()
        for i, v in zip(all_i, all_v):
            keep = i >= 0
            out.index_copy_(0, i[keep], v[keep])
        return out

    assert torch.equal(gather(), sync.share_rows(table, [(index, new)], "x"))  # the same table either way
    t_reduce = timed(lambda: sync.share_rows(table, [(index, new)], "x"))
    t_gather = timed(gather)

    def alm(group):
        x = torch.zeros(1, requires_grad=True)
        return HierarchicalALM(torch.optim.SGD([x], lr=0.1), [
            ConstraintBlock("rows", cones.Nonpositive(), penalty=1.0, shape=(ROWS,))], process_group=group,
            check_schedules=False, method=IALM())  # fmt: skip

    synced, local = alm("auto"), alm(None)
    t_synced = timed(lambda: synced.update_multipliers({"rows": (new, index)}))
    t_local = timed(lambda: local.update_multipliers({"rows": (new, index)}))
    n_reduce = ROWS * (4 + 4)  # float32 changes + int32 counts
    n_gather = index.numel() * (8 + 4)  # int64 index + float32 value per own row
    sent_reduce, sent_gather = 2 * n_reduce * (world - 1) / world, n_gather * (world - 1)
    if rank == 0:
        print(f"{ROWS:,} rows, {world} ranks (gloo, CPU, 1 thread each); medians of {REPS}")
        print()
        print("| what | median | bytes sent per rank |")
        print("|---|---|---|")
        print(f"| rows to every rank: all-reduce of changes + counts (lexalm) | {t_reduce * 1e3:.2f} ms | "
              f"{sent_reduce / 1e6:.2f} MB |")  # fmt: skip
        gathered = f"{t_gather * 1e3:.2f} ms | {sent_gather / 1e6:.2f} MB"
        print(f"| rows to every rank: all-gather of (index, value) | {gathered} |")
        print(f"| update_multipliers, with the process group | {t_synced * 1e3:.2f} ms | |")
        print(f"| update_multipliers, this rank alone (no sync) | {t_local * 1e3:.2f} ms | |")
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
