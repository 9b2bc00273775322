"""HierarchicalALM under torch.distributed: 2 gloo processes against 1 process over the union of the data."""

from __future__ import annotations

import socket

import pytest
import torch
import torch.multiprocessing as mp
from dist_worker import INNER, OUTER, N, train, worker

pytestmark = pytest.mark.skipif(not torch.distributed.is_available(), reason="no torch.distributed")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(tmp_path, mismatch=False, default=False):
    mp.spawn(worker, args=(2, free_port(), str(tmp_path), mismatch, OUTER, INNER, default), nprocs=2, join=True)
    return [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(2)]


def test_two_ranks_equal_one_process_over_the_union(tmp_path):
    ranks = spawn(tmp_path)
    for r in ranks:
        assert "error" not in r, r.get("trace")
    ref = train(torch.arange(N), ddp=False)
    for r in ranks:
        assert torch.allclose(r["params"], ref["params"], atol=1e-10, rtol=0), (r["params"] - ref["params"]).abs().max()
        for name, lam in ref["multipliers"].items():
            assert torch.allclose(r["multipliers"][name], lam, atol=1e-10, rtol=0), name
        assert r["report"] == pytest.approx(ref["report"], abs=1e-10)
    assert ref["multipliers"]["cap"].abs().max() > 1e-3  # the indexed block is active: the test can fail
    assert ref["multipliers"]["mean_pred"].abs().max() > 1e-3
    # identical tables on both ranks, bit for bit; a rank-0 state dict loads in one process
    assert torch.equal(ranks[0]["multipliers"]["cap"], ranks[1]["multipliers"]["cap"])
    from dist_worker import D

    from lexalm import IALM, ConstraintBlock, HierarchicalALM, cones

    model = torch.nn.Linear(D, 1).double()  # one process, the same shapes as on the ranks
    alm = HierarchicalALM(torch.optim.SGD(model.parameters(), lr=0.05), [
        ConstraintBlock("mean_pred", cones.Nonpositive(), priority=0, penalty=2.0, shape=(1,), dtype=torch.float64),
        ConstraintBlock("cap", cones.Nonpositive(), priority=1, penalty=1.0, shape=(N,), dtype=torch.float64),
    ], check_schedules=False, method=IALM())  # fmt: skip
    alm.load_state_dict(ranks[0]["state"])
    assert torch.equal(alm.multipliers("cap"), ranks[0]["multipliers"]["cap"])


def test_mismatched_shapes_fail_on_every_rank_with_a_clear_error(tmp_path):
    ranks = spawn(tmp_path, mismatch=True)
    for r in ranks:
        assert "error" in r and "ranks disagree" in r["error"] and "cap" in r["error"], r


def test_the_default_method_on_two_ranks_equals_one_process_over_the_union(tmp_path):
    """lexalm's default (ShiftAware: its stages, shift tables and the gradients it observes) under DDP: both ranks
    end where one process over the union does, figures, multipliers and shifts to 1e-10."""
    ranks = spawn(tmp_path, default=True)
    for r in ranks:
        assert "error" not in r, r.get("trace")
    ref = train(torch.arange(N), ddp=False, default=True)
    for r in ranks:
        assert torch.allclose(r["params"], ref["params"], atol=1e-10, rtol=0), (r["params"] - ref["params"]).abs().max()
        for name, lam in ref["multipliers"].items():
            assert torch.allclose(r["multipliers"][name], lam, atol=1e-10, rtol=0), name
        assert r["report"] == pytest.approx(ref["report"], abs=1e-10)
    assert any(v != 0 for k, v in ref["report"].items() if "multiplier_norm" in k)  # the test can fail


def test_each_alm_accepts_only_the_process_groups_it_can_sync():
    """ "auto" without a group (or with one rank) syncs nothing; a bad value is an error; StagedALM refuses a group."""
    import datetime

    import torch.distributed as dist

    from lexalm import IALM, ConstraintBlock, HierarchicalALM, StagedALM, cones
    from lexalm.distributed import sync_for

    assert sync_for(None) is None and sync_for("auto") is None  # no group initialized in this process
    with pytest.raises(ValueError, match="process_group must be"):
        sync_for("everyone")
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{free_port()}", rank=0, world_size=1,
                            timeout=datetime.timedelta(seconds=30))  # fmt: skip
    try:
        x = torch.zeros(1, requires_grad=True)
        blocks = [ConstraintBlock("a", cones.Zero(), shape=(1,))]
        assert HierarchicalALM(torch.optim.SGD([x], lr=0.1), blocks, method=IALM())._sync is None  # private: one rank
        group = dist.new_group([0])
        synced = HierarchicalALM(torch.optim.SGD([x], lr=0.1), blocks, process_group=group, method=IALM())
        synced.update_multipliers({"a": torch.tensor([2.0])})  # one rank: the same update as without a group
        assert synced.multipliers("a").tolist() == [-30.0]
        with pytest.raises(ValueError, match="StagedALM does not synchronize"):
            StagedALM(torch.optim.SGD([x], lr=0.1), [ConstraintBlock("a", cones.Zero(), shape=(1,))],
                      process_group=group)  # fmt: skip
    finally:
        dist.destroy_process_group()
