"""Behaviour cloning through lexalm.HierarchicalALM: the three methods, with checkpoints and resume.

Each inner step draws a uniform minibatch of ``batch`` rows: the BC loss, block
A's rows, and (``ped_sampling="in_batch"``, the default) block B's rows are
its visible-pedestrian rows, so the two blocks' opposing pulls act on the same
samples. ``ped_sampling="stratified"`` draws B's rows as a batch of their own
(``ped_batch`` rows) instead; the README compares the two. The learning rate
follows a cosine from ``lr`` to ``lr * inner_lr_final`` within every inner loop,
so that each inner solve ends with small steps. After each inner loop every
multiplier is updated on the full dataset, in chunks, as one outer iteration.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tensordict import TensorDict
from torch import nn
from tqdm.auto import tqdm

from lexalm import ConstraintBlock, HierarchicalALM, StagedALM, cones, schedules

from .config import Config
from .constraints import braking_residual, total_acc_residual
from .dataset import replay_buffer
from .env import OBS_DIM

METHODS = ("hierarchical", "acc_only", "flat")

# The hierarchical method's penalties (B high, A low) by name; "paper" is the appendix's.
HIERARCHICAL_SCHEDULES = {
    "paper": (schedules.Constant(15.0), schedules.Harmonic(5.0)),
    "polynomial": (schedules.Polynomial(15.0, 1), schedules.Harmonic(5.0)),
    "polynomial2": (schedules.Polynomial(15.0, 2), schedules.Constant(5.0)),
    "geometric": (schedules.Geometric(15.0, 1.5, cap=1e4), schedules.Constant(5.0)),
    "staged": (None, None),  # lexalm.StagedALM with STAGED below
}
# StagedALM for the toy car: B's penalty as the paper's, A's squared distance weighed as A's first penalty, the
# behaviour-cloning loss kept in the stages (a network with the objective off would forget its task), and
# stages ended by count, since Adam's inner solves never settle to a tolerance: 2 outer iterations for B's shift,
# 5 for A's, the rest of the budget on the shifted problem.
STAGED = {"penalty": 15.0, "distance_weight": 5.0, "objective_weight": 1.0, "max_stage_iterations": [2, 5]}


def mlp(hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = OBS_DIM
    for h in hidden:
        layers += [nn.Linear(width, h), nn.Tanh()]
        width = h
    layers.append(nn.Linear(width, 2))
    return nn.Sequential(*layers)


class Policy(nn.Module):
    """observation -> (a, tau): the MLP predicts standardized actions."""

    def __init__(self, hidden: tuple[int, ...], mean: torch.Tensor, std: torch.Tensor) -> None:
        super().__init__()
        self.net = mlp(hidden)
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clone())

    def unscale(self, pred_std: torch.Tensor) -> torch.Tensor:
        return pred_std * self.std + self.mean

    def bc_loss(self, pred_std: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The behaviour-cloning loss: mean squared error in standardized action units."""
        return (pred_std - (action - self.mean) / self.std).square().mean()

    def forward(self, obs: torch.Tensor, standardized: bool = False) -> torch.Tensor:
        """The action (or, with ``standardized=True``, the network's standardized output: what DDP wraps)."""
        pred = self.net(obs)
        return pred if standardized else self.unscale(pred)

    def act(self, td: TensorDict) -> TensorDict:
        with torch.no_grad():
            td.set("action", self(td.get("observation")))
        return td


@dataclass
class Data:
    """The training set and what the constraints need of it."""

    td: TensorDict
    ped_rows: torch.Tensor  # dataset rows of B's rows (visible pedestrian), in B-row order

    @property
    def n(self) -> int:
        return self.td.shape[0]

    @classmethod
    def build(cls, td: TensorDict) -> Data:
        return cls(td, td.get("ped_visible").squeeze(-1).nonzero().squeeze(-1))


def make_blocks(method: str, data: Data, cfg: Config) -> list[ConstraintBlock]:
    n_a, n_b = data.n, data.ped_rows.numel()
    harmonic = schedules.Harmonic(5.0)
    if method == "hierarchical":
        if cfg.train.schedule not in HIERARCHICAL_SCHEDULES:
            raise ValueError(f"schedule must be one of {sorted(HIERARCHICAL_SCHEDULES)}, got {cfg.train.schedule!r}")
        gamma_b, gamma_a = HIERARCHICAL_SCHEDULES[cfg.train.schedule]
        return [
            ConstraintBlock("pedestrian", cones.Nonpositive(), priority=0, penalty=gamma_b, shape=(n_b,)),
            ConstraintBlock("total_acc", cones.Nonpositive(), priority=1, penalty=gamma_a, shape=(n_a,)),
        ]
    if method == "acc_only":
        return [ConstraintBlock("total_acc", cones.Nonpositive(), priority=0, penalty=harmonic, shape=(n_a,))]
    if method == "flat":
        # Under "mean" a row of a block weighs penalty / rows. "per_row" gives A and B rows the
        # same weight (the paper's "treated equally", its sum form up to a global 1/N_A);
        # "per_block" gives each block the same total weight.
        scale = n_b / n_a if cfg.train.flat_normalization == "per_row" else 1.0
        return [
            ConstraintBlock("pedestrian", cones.Nonpositive(), priority=0, penalty=15.0 * scale, shape=(n_b,)),
            ConstraintBlock("total_acc", cones.Nonpositive(), priority=0, penalty=15.0, shape=(n_a,)),
        ]
    raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")


def a_residual(pred: torch.Tensor, batch: TensorDict, cfg: Config) -> torch.Tensor:
    """Block A's rows at the (de-standardized) predictions ``pred`` of ``batch``."""
    return total_acc_residual(pred, batch.get("state")[..., 3], cfg.env.wheelbase, cfg.constraints)


def b_residual(pred: torch.Tensor, batch: TensorDict, cfg: Config) -> torch.Tensor:
    """Block B's rows at the predictions ``pred`` of (visible-pedestrian) ``batch``."""
    return braking_residual(pred, batch.get("state")[..., 3], batch.get("d_ped").squeeze(-1), cfg.constraints)


def outer_update(
    alm: HierarchicalALM, policy: Policy, data: Data, cfg: Config, chunk: int = 65536, shard: Shard | None = None
) -> None:
    """All multipliers at the current policy, over the dataset (this rank's shard of it), chunk by chunk."""
    names = {b.name for b in alm.blocks}
    shard = shard or Shard.whole(data)
    with torch.no_grad(), alm.outer_update() as upd:
        for start in range(0, shard.rows.numel(), chunk):
            rows = shard.rows[start : start + chunk]
            part = data.td[rows]
            upd.add({"total_acc": (a_residual(policy(part.get("observation")), part, cfg), rows)})
        if "pedestrian" in names:
            for start in range(0, shard.ped.numel(), chunk):
                idx = shard.ped[start : start + chunk]
                part = data.td[data.ped_rows[idx]]
                upd.add({"pedestrian": (b_residual(policy(part.get("observation")), part, cfg), idx)})


@dataclass
class Shard:
    """The dataset rows one rank trains on (rows ``rank::world``), and its B rows (numbers into ``ped_rows``)."""

    rows: torch.Tensor
    ped: torch.Tensor
    rank: int = 0
    world: int = 1

    @classmethod
    def whole(cls, data: Data) -> Shard:
        dev = data.td.device
        return cls(torch.arange(data.n, device=dev), torch.arange(data.ped_rows.numel(), device=dev))

    @classmethod
    def of(cls, data: Data, rank: int, world: int) -> Shard:
        rows = torch.arange(rank, data.n, world, device=data.td.device)
        ped = ((data.ped_rows % world) == rank).nonzero().squeeze(-1)
        return cls(rows, ped, rank, world)


def atomic_save(obj: object, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(
    method: str,
    data: Data,
    cfg: Config,
    seed: int,
    ckpt: Path | None = None,
    resume: bool = False,
    progress: bool = True,
) -> tuple[Policy, HierarchicalALM, list[dict]]:
    """Train one method; returns the policy, its HierarchicalALM and the report of every outer iteration."""
    tc = cfg.train
    world = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
    rank = dist.get_rank() if world > 1 else 0
    torch.manual_seed(seed)  # the same initial network for every method (and every rank)
    act = data.td.get("action")
    device = act.device
    policy = Policy(tc.hidden, act.mean(0), act.std(0)).to(device)
    # under torchrun: DDP averages the gradients, lexalm keeps the multipliers identical (lexalm.distributed)
    model = nn.parallel.DistributedDataParallel(policy) if world > 1 else policy
    opt = torch.optim.Adam(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    blocks = make_blocks(method, data, cfg)
    if method == "hierarchical" and tc.schedule == "staged":
        alm: HierarchicalALM = StagedALM(opt, blocks, **STAGED)
    else:
        alm = HierarchicalALM(opt, blocks, check_schedules=method != "flat")
    with_b = any(b.name == "pedestrian" for b in alm.blocks)
    if tc.ped_sampling not in ("in_batch", "stratified"):
        raise ValueError(f"ped_sampling must be 'in_batch' or 'stratified', got {tc.ped_sampling!r}")
    stratified = with_b and tc.ped_sampling == "stratified"
    if world > 1 and (stratified or tc.batch % world):
        raise ValueError(f"under torch.distributed use ped_sampling='in_batch' and a batch divisible by {world}")
    shard = Shard.of(data, rank, world)  # rows rank::world; each rank samples batch / world of its own
    # in-memory copies of what a step reads: indexing memmaps of every key costs more than the step
    train_td = data.td[shard.rows].select("observation", "state", "action", "d_ped").clone()
    uniform = replay_buffer(train_td, tc.batch // world, device)
    ped_td = data.td[data.ped_rows].select(*train_td.keys()).clone() if stratified else None
    ped = replay_buffer(ped_td, tc.ped_batch, device) if ped_td is not None else None
    b_row_of = torch.full((data.n,), -1, dtype=torch.long, device=device)
    b_row_of[data.ped_rows] = torch.arange(data.ped_rows.numel(), device=device)
    history: list[dict] = []
    if resume and ckpt is not None and ckpt.exists():
        state = torch.load(ckpt, weights_only=True, map_location=device)
        policy.load_state_dict(state["policy"])
        alm.load_state_dict(state["alm"])
        torch.set_rng_state(state["rng"].cpu())
        history = [dict(h) for h in state["history"]]
    bar = tqdm(total=tc.outer * tc.inner, initial=alm.outer_iteration * tc.inner, desc=method,
               disable=not progress or rank > 0, dynamic_ncols=True)  # fmt: skip
    while alm.outer_iteration < tc.outer:
        for k in range(tc.inner):
            # cosine from lr to lr * inner_lr_final over each inner loop: the inner solve's error shrinks
            factor = tc.inner_lr_final + (1 - tc.inner_lr_final) * 0.5 * (1 + math.cos(math.pi * k / tc.inner))
            for group in alm.param_groups:
                group["lr"] = tc.lr * factor
            batch = uniform.sample()
            index = shard.rows[batch.get("index").to(device)]  # dataset rows
            pred_std = model(batch.get("observation"), standardized=True)
            pred = policy.unscale(pred_std)
            bc = policy.bc_loss(pred_std, batch.get("action"))
            given = {"total_acc": (a_residual(pred, batch, cfg), index)}
            if with_b and tc.ped_sampling == "in_batch":
                b_index = b_row_of[index]
                vis = b_index >= 0
                given["pedestrian"] = (b_residual(policy.unscale(pred_std[vis]), batch[vis], cfg), b_index[vis])
            elif with_b:
                pb = ped.sample()
                given["pedestrian"] = (b_residual(policy(pb.get("observation")), pb, cfg), pb.get("index").to(device))
            lagrangian = alm.lagrangian(bc, given)
            alm.zero_grad()
            lagrangian.backward()
            alm.step()
            bar.update()
        outer_update(alm, policy, data, cfg, shard=shard)
        rep = alm.report().to_dict()
        rep["bc_mse_train"] = float(bc.detach())
        history.append(rep)
        bar.set_postfix(outer=alm.outer_iteration, bc=f"{rep['bc_mse_train']:.3f}", **{
            k.split("/")[1] + "_max": f"{v:.3f}" for k, v in rep.items() if k.endswith("violation_max")})  # fmt: skip
        if ckpt is not None and rank == 0:
            atomic_save({"policy": policy.state_dict(), "alm": alm.state_dict(), "rng": torch.get_rng_state(),
                         "history": history}, ckpt)  # fmt: skip
    bar.close()
    return policy, alm, history
