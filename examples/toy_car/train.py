"""Behaviour cloning through lexalm.HierarchicalALM: the paper's three methods and lexalm's defaults, with checkpoints
and resume.

Each inner step draws a uniform minibatch of ``batch`` rows: the BC loss, block
A's rows, and (``ped_sampling="in_batch"``, the default) block B's rows are
its visible-pedestrian rows, so the two blocks' opposing pulls act on the same
samples. ``ped_sampling="stratified"`` draws B's rows as a batch of their own
(``ped_batch`` rows) instead; the README compares the two. The learning rate
follows a cosine from ``lr`` to ``lr * inner_lr_final`` within every inner loop
(a ``CosineAnnealingWarmRestarts`` on the ALM), so that each inner solve ends
with small steps. After each inner loop every multiplier is updated on the full
dataset, in chunks, as one outer iteration.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from tensordict import TensorDict
from torch import nn
from tqdm.auto import tqdm

from lexalm import IALM, ConstraintBlock, HierarchicalALM, Ladder, ShiftAware, StagedALM, cones, schedules

from .config import AccRows, Config, ladder_settings
from .constraints import braking_residual, total_acc_residual
from .dataset import load_or_generate, replay_buffer
from .env import OBS_DIM

METHODS = ("hierarchical", "acc_only", "flat", "lexalm")
"""The paper's three methods (its Algorithm 1 with its penalties: ``lexalm.IALM``) and ``lexalm``: the hierarchical
method's blocks and priorities under the library's defaults (no penalty given: ``lexalm.ShiftAware``)."""

# The hierarchical method's penalties (B high, A low) by TrainConfig.schedule; "paper" is the appendix's.
HIERARCHICAL_SCHEDULES = {
    "paper": (schedules.Constant(15.0), schedules.Harmonic(5.0)),
    "polynomial": (schedules.Polynomial(15.0, 1), schedules.Harmonic(5.0)),
    "polynomial2": (schedules.Polynomial(15.0, 2), schedules.Constant(5.0)),
    "geometric": (schedules.Geometric(15.0, 1.5, cap=1e4), schedules.Constant(5.0)),
    "default": (None, None),  # lexalm's defaults (15(i+1)^2 | 5/(i+1) and the row factors)
}
# schedule="staged": lexalm.StagedALM with these arguments. B's penalty as the paper's, A's squared distance weighed
# as A's first penalty, the behaviour-cloning loss kept in the stages (a network with the objective off would forget
# its task), and stages ended by count, since Adam's inner solves never settle to a tolerance: 2 outer iterations
# for B's shift, 5 for A's, the rest of the budget on the shifted problem.
STAGED = {"penalty": 15.0, "distance_weight": 5.0, "objective_weight": 1.0, "max_stage_iterations": [2, 5]}
SCHEDULES = (*HIERARCHICAL_SCHEDULES, "staged")  # every value of TrainConfig.schedule


def mlp(hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = OBS_DIM
    for h in hidden:
        layers += [nn.Linear(width, h), nn.Tanh()]
        width = h
    layers.append(nn.Linear(width, 2))
    return nn.Sequential(*layers)


def slow_bf16(device: str | torch.device) -> str | None:
    """Why bfloat16 autocast would be slow on ``device`` (a CPU without AVX512-BF16 or AMX emulates bfloat16 matrix
    products: many times slower than float32, see benchmarks/README.md), or None (native, or not known)."""
    if torch.device(device).type != "cpu":
        return None
    native = [getattr(torch.cpu, f"_is_{kind}_supported", None) for kind in ("avx512_bf16", "amx_tile")]
    if any(f is None for f in native) or any(f() for f in native):  # type: ignore[misc]
        return None
    return (
        f"--precision bf16 on a CPU without AVX512-BF16 or AMX (torch's CPU capability: "
        f"{torch.backends.cpu.get_cpu_capability()}): bfloat16 matrix products are emulated and a step is many times "
        "slower than in fp32; use --precision fp32 on this machine"
    )


class Policy(nn.Module):
    """observation -> (a, tau): the MLP predicts standardized actions.

    With ``bf16=True`` the network runs under bfloat16 autocast (matrix products on the CPU's AMX or a GPU's tensor
    cores); its weights, its outputs and everything computed from them (the BC loss, the constraint residuals, the
    multipliers) stay float32.
    """

    def __init__(self, hidden: tuple[int, ...], mean: torch.Tensor, std: torch.Tensor, bf16: bool = False) -> None:
        super().__init__()
        self.net = mlp(hidden)
        self.bf16 = bf16
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clone())

    def unscale(self, pred_std: torch.Tensor) -> torch.Tensor:
        return pred_std * self.std + self.mean

    def bc_loss(self, pred_std: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The behaviour-cloning loss: mean squared error in standardized action units."""
        return (pred_std - (action - self.mean) / self.std).square().mean()

    def forward(self, obs: torch.Tensor, standardized: bool = False) -> torch.Tensor:
        """The action (or, with ``standardized=True``, the network's standardized output: what DDP wraps)."""
        with torch.autocast(obs.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            pred = self.net(obs)
        pred = pred.float()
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

    def acc_rows(self, which: AccRows) -> torch.Tensor | None:
        """The dataset rows of block A's rows, in A-row order (``TrainConfig.acc_rows``).

        Returns:
            None for ``"all"`` (A's row ``i`` is dataset row ``i``); for ``"not_visible"`` the rows without a visible
            pedestrian.
        """
        return None if which == "all" else (~self.td.get("ped_visible").squeeze(-1)).nonzero().squeeze(-1)


def row_numbers(rows: torch.Tensor, n: int) -> torch.Tensor:
    """A block's row number of each of ``n`` dataset rows, -1 where it has none; ``rows``: the block's dataset rows."""
    number = torch.full((n,), -1, dtype=torch.long, device=rows.device)
    number[rows] = torch.arange(rows.numel(), device=rows.device)
    return number


def make_blocks(method: str, data: Data, cfg: Config) -> list[ConstraintBlock]:
    """The constraint blocks of ``method`` (for ``schedule="staged"``, without penalties: StagedALM sets its own)."""
    a_rows, n_b = data.acc_rows(cfg.train.acc_rows), data.ped_rows.numel()
    n_a = data.n if a_rows is None else a_rows.numel()
    harmonic = schedules.Harmonic(5.0)
    if method == "lexalm":  # the hierarchical method's blocks and priorities, nothing set
        return [
            ConstraintBlock("pedestrian", cones.Nonpositive(), priority=0, shape=(n_b,)),
            ConstraintBlock("total_acc", cones.Nonpositive(), priority=1, shape=(n_a,)),
        ]
    if method == "hierarchical":
        schedule = cfg.train.schedule
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {sorted(SCHEDULES)}, got {schedule!r}")
        gamma_b, gamma_a = HIERARCHICAL_SCHEDULES.get(schedule, (None, None))  # staged: StagedALM sets them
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


def make_alm(method: str, data: Data, cfg: Config, optimizer: torch.optim.Optimizer) -> HierarchicalALM:
    """The ALM of ``method`` around ``optimizer``: the paper's methods a HierarchicalALM with ``method=IALM()`` (or a
    StagedALM for ``schedule="staged"``), ``lexalm`` a HierarchicalALM with the defaults."""
    blocks = make_blocks(method, data, cfg)
    if method == "lexalm":
        if not cfg.train.ladder:
            return HierarchicalALM(optimizer, blocks)
        ladder = Ladder(**ladder_settings(cfg.train.ladder))
        return HierarchicalALM(optimizer, blocks, method=ShiftAware(inexact=ladder))
    if method == "hierarchical" and cfg.train.schedule == "staged":
        return StagedALM(optimizer, blocks, **STAGED)
    return HierarchicalALM(optimizer, blocks, method=IALM(), check_schedules=method != "flat")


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
    a_rows = data.acc_rows(cfg.train.acc_rows)
    a_number = None if a_rows is None else row_numbers(a_rows, data.n)
    with torch.no_grad(), alm.outer_update() as upd:
        for start in range(0, shard.rows.numel(), chunk):
            rows = shard.rows[start : start + chunk]
            index = rows  # the chunk's A-row numbers
            if a_number is not None:
                rows = rows[a_number[rows] >= 0]
                index = a_number[rows]
            part = data.td[rows]
            upd.add({"total_acc": (a_residual(policy(part.get("observation")), part, cfg), index)})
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
    """``torch.save`` to a temporary file of this process's own, then renamed over ``path``: a reader sees the old
    file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# TrainConfig fields added after checkpoints first recorded their run, with the value older checkpoints trained with
ADDED_FIELDS = {"acc_rows": "all"}


class ResumeError(ValueError):
    """A checkpoint that cannot be resumed: unreadable, or made by another run."""


def run_record(method: str, cfg: Config, seed: int) -> dict:
    """What a checkpoint records of the run that made it: everything that shapes training (not the evaluation)."""
    whole = cfg.to_dict()
    keep = ("preset", "env", "expert", "constraints", "train", "demos", "demo_time")
    return json.loads(json.dumps({"method": method, "seed": seed, **{k: whole[k] for k in keep}}))


def _differences(saved: object, now: object, path: str = "") -> list[str]:
    if isinstance(saved, dict) and isinstance(now, dict):
        keys = sorted(set(saved) | set(now))
        return [d for k in keys for d in _differences(saved.get(k), now.get(k), f"{path}{k}.")]
    return [] if saved == now else [f"{path[:-1]} {saved!r} there, {now!r} here"]


def training_seconds(history: list[dict]) -> float | None:
    """The training time of the outer iterations in ``history``, over every sitting that resumed the run; ``None``
    where an iteration's time is not known (a checkpoint older than the per-iteration times)."""
    if any("seconds" not in h for h in history):
        return None
    return sum(h["seconds"] for h in history)


def read_checkpoint(ckpt: Path, record: dict, device: torch.device | str) -> dict:
    """The checkpoint at ``ckpt``, checked readable and made by the run ``record`` describes.

    A resumed run may ask for more outer iterations than the checkpoint's run did (it continues), never fewer
    than it has done; every other difference is refused.

    Raises:
        ResumeError: naming the file, what is wrong and what to do.
    """
    advice = "delete it, or run without --resume (or with another --out)"
    try:
        state = torch.load(ckpt, weights_only=True, map_location=device)
    except Exception as err:
        raise ResumeError(
            f"checkpoint {ckpt} cannot be read ({type(err).__name__}): it is empty, truncated or not a torch "
            f"checkpoint; {advice}"
        ) from err
    needed = {"run", "policy", "alm", "rng", "lr_schedule", "history"}
    if not isinstance(state, dict) or not needed <= set(state):
        raise ResumeError(f"checkpoint {ckpt} is not a checkpoint of this version of the toy car; {advice}")
    done = len(state["history"])
    saved = json.loads(json.dumps(state["run"]))
    if done > record["train"]["outer"]:
        raise ResumeError(f"checkpoint {ckpt} has {done} outer iterations, this run asks for train.outer = "
                          f"{record['train']['outer']}; {advice}")  # fmt: skip
    saved["train"]["outer"] = record["train"]["outer"]  # may grow: the run continues
    for name, value in ADDED_FIELDS.items():  # a checkpoint older than the field trained with this value
        saved["train"].setdefault(name, value)
    diff = _differences(saved, record)
    if diff:
        raise ResumeError(f"checkpoint {ckpt} was made by another run: " + "; ".join(diff) + f"; {advice}")
    return state


@dataclass
class Run:
    """One method's training: what it updates, and the report of every outer iteration so far."""

    policy: Policy
    model: nn.Module  # the policy's network as the steps call it (DDP under torch.distributed)
    alm: HierarchicalALM
    lr_schedule: torch.optim.lr_scheduler.LRScheduler
    history: list[dict]

    def checkpoint(self, record: dict) -> dict:
        return {"run": record, "policy": self.policy.state_dict(), "alm": self.alm.state_dict(),
                "rng": torch.get_rng_state(), "lr_schedule": self.lr_schedule.state_dict(),
                "history": self.history}  # fmt: skip

    def restore(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.alm.load_state_dict(state["alm"])
        self.lr_schedule.load_state_dict(state["lr_schedule"])
        torch.set_rng_state(state["rng"].cpu())
        self.history = [dict(h) for h in state["history"]]


def start(method: str, data: Data, cfg: Config, seed: int, world: int) -> Run:
    """The initial policy (the same for every method and rank), its optimizer, ALM and learning-rate schedule.

    Within every inner loop the learning rate follows a cosine from ``lr`` to ``lr * inner_lr_final``
    (``CosineAnnealingWarmRestarts`` with one restart per outer iteration): each inner solve ends with small steps.
    """
    tc = cfg.train
    torch.manual_seed(seed)
    act = data.td.get("action")
    policy = Policy(tc.hidden, act.mean(0), act.std(0), bf16=tc.precision == "bf16").to(act.device)
    # under torchrun: DDP averages the gradients, lexalm keeps the multipliers identical (lexalm.distributed)
    model = nn.parallel.DistributedDataParallel(policy) if world > 1 else policy
    opt = torch.optim.Adam(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    alm = make_alm(method, data, cfg, opt)
    lr_schedule = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
        alm, T_0=tc.inner, eta_min=tc.lr * tc.inner_lr_final
    )
    return Run(policy, model, alm, lr_schedule, [])


class Batches:
    """Each inner step's rows: a uniform minibatch of ``batch`` rows (the BC loss and block A), and block B's rows:
    the minibatch's visible-pedestrian rows (``ped_sampling="in_batch"``) or a batch of ``ped_batch`` of them."""

    def __init__(self, data: Data, cfg: Config, shard: Shard, with_b: bool) -> None:
        tc, device = cfg.train, data.td.device
        self.cfg, self.shard, self.with_b = cfg, shard, with_b
        self.stratified = with_b and tc.ped_sampling == "stratified"
        if shard.world > 1 and (self.stratified or tc.batch % shard.world):
            raise ValueError(
                f"under torch.distributed use ped_sampling='in_batch' and a batch divisible by {shard.world}"
            )
        # in-memory copies of what a step reads: indexing memmaps of every key costs more than the step
        train_td = data.td[shard.rows].select("observation", "state", "action", "d_ped").clone()
        self.uniform = replay_buffer(train_td, tc.batch // shard.world, device)  # each rank samples its own shard
        if self.stratified:
            self.ped = replay_buffer(data.td[data.ped_rows].select(*train_td.keys()).clone(), tc.ped_batch, device)
        self.b_row_of = row_numbers(data.ped_rows, data.n)
        a_rows = data.acc_rows(tc.acc_rows)
        self.a_row_of = None if a_rows is None else row_numbers(a_rows, data.n)  # None: A's row i is dataset row i

    def step_loss(self, run: Run) -> tuple[torch.Tensor, torch.Tensor]:
        """One step's behaviour-cloning loss and Lagrangian."""
        cfg, policy = self.cfg, run.policy
        batch = self.uniform.sample()
        index = self.shard.rows[batch.get("index").to(self.shard.rows.device)]  # dataset rows
        pred_std = run.model(batch.get("observation"), standardized=True)
        pred = policy.unscale(pred_std)
        bc = policy.bc_loss(pred_std, batch.get("action"))
        a_pred, a_batch, a_index = pred, batch, index  # A's rows: the whole batch, or its rows among A's
        if self.a_row_of is not None:
            keep = self.a_row_of[index] >= 0
            a_pred, a_batch, a_index = pred[keep], batch[keep], self.a_row_of[index[keep]]
        given = {"total_acc": (a_residual(a_pred, a_batch, cfg), a_index)}
        if self.with_b and not self.stratified:
            b_index = self.b_row_of[index]
            vis = b_index >= 0
            given["pedestrian"] = (b_residual(pred[vis], batch[vis], cfg), b_index[vis])
        elif self.with_b:
            pb = self.ped.sample()
            given["pedestrian"] = (b_residual(policy(pb.get("observation")), pb, cfg), pb.get("index").to(index.device))
        return bc, run.alm.lagrangian(bc, given)


def train(
    method: str,
    data: Data,
    cfg: Config,
    seed: int,
    ckpt: Path | None = None,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> tuple[Policy, HierarchicalALM, list[dict]]:
    """Train one method; returns the policy, its HierarchicalALM and the report of every outer iteration.

    With ``ckpt``, a checkpoint is written there after every outer iteration; with ``resume`` too, training
    continues from it (:func:`read_checkpoint` says which checkpoints are refused).
    """
    tc, t0 = cfg.train, time.perf_counter()
    world = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
    rank = dist.get_rank() if world > 1 else 0
    run = start(method, data, cfg, seed, world)
    alm = run.alm
    shard = Shard.of(data, rank, world)  # rows rank::world
    batches = Batches(data, cfg, shard, with_b=any(b.name == "pedestrian" for b in alm.blocks))
    record = run_record(method, cfg, seed)
    if resume and ckpt is not None and ckpt.exists():
        run.restore(read_checkpoint(ckpt, record, data.td.device))
    bar = tqdm(total=tc.outer * tc.inner, initial=alm.outer_iteration * tc.inner, desc=method,
               disable=not progress or rank > 0, dynamic_ncols=True)  # fmt: skip
    while alm.outer_iteration < tc.outer:
        began = time.perf_counter()
        for _ in range(tc.inner):
            bc, lagrangian = batches.step_loss(run)
            alm.zero_grad()
            lagrangian.backward()
            alm.step()
            run.lr_schedule.step()
            bar.update()
        outer_update(alm, run.policy, data, cfg, shard=shard)
        rep = alm.report().to_dict()
        rep["bc_mse_train"] = float(bc.detach())
        rep["seconds"] = time.perf_counter() - began  # checkpointed with the history: a resumed run's time adds up
        run.history.append(rep)
        maxima = {k.split("/")[1] + "_max": f"{v:.3f}" for k, v in rep.items() if k.endswith("violation_max")}
        bar.set_postfix(outer=alm.outer_iteration, bc=f"{rep['bc_mse_train']:.3f}", **maxima)
        if not progress and rank == 0 and log is not None:  # one line per outer iteration instead of a bar
            log(
                f"{method}: outer {alm.outer_iteration}/{tc.outer}, bc {rep['bc_mse_train']:.3f}, "
                + ", ".join(f"{k} {v}" for k, v in maxima.items())
                + f" ({time.perf_counter() - t0:.0f} s)"
            )
        if ckpt is not None and rank == 0:
            atomic_save(run.checkpoint(record), ckpt)
    bar.close()
    return run.policy, alm, run.history


def train_in_worker(
    method: str, cfg: Config, seed: int, dataset: Path, ckpt: Path, resume: bool, device: str, threads: int
) -> None:
    """Train ``method`` in a worker process of its own (``python -m examples.toy_car --jobs N``, N > 1).

    The worker reads the dataset from the cache at ``dataset`` (its parent wrote it before starting any worker), runs
    ``threads`` torch threads, and logs one line per outer iteration on stderr, each line naming ``method`` (no bar).
    What it leaves is the checkpoint at ``ckpt``, written after every outer iteration as :func:`train` writes it:
    the parent loads the finished one (``train(..., resume=True)`` returns without a step) and evaluates it.
    """
    torch.set_num_threads(threads)
    prefix = f"{method}: "

    def log(msg: str) -> None:
        print(msg if msg.startswith(prefix) else prefix + msg, file=sys.stderr, flush=True)

    data = Data.build(load_or_generate(cfg, dataset, cfg.demos, seed, log).to(device))
    train(method, data, cfg, seed, ckpt=ckpt, resume=resume, progress=False, log=log)
