"""The comparison: ``python -m examples.toy_car [--preset quick|paper] [--seed 0] [--out DIR]``.

Builds or loads the dataset, trains the paper's three methods (hierarchical / acceleration-only / flat, its
Algorithm 1: ``method=lexalm.IALM()``) and ``lexalm`` (the hierarchical blocks under the library's defaults)
through lexalm.HierarchicalALM, evaluates them and the expert on the same 2000
closed-loop rollouts, prints Table I, writes results.json and the figures.
With ``--jobs N`` (default: one per CPU core, at most one per method) the methods
train in N worker processes at once, each writing its checkpoint, which this
process loads and evaluates: the results of training them one after another.
Under ``torchrun --nproc_per_node N -m examples.toy_car`` every rank trains on
its shard of the dataset (DDP, gloo on CPU, nccl on CUDA) and rank 0 evaluates.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import datetime
import fcntl
import json
import multiprocessing
import os
import sys
import time
import warnings
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

import torch
import torch.distributed as dist

from lexalm import HierarchicalALM

from . import figures
from .config import Config, TrainConfig, preset
from .dataset import load_or_generate
from .evaluate import metrics, required_deceleration, rollout
from .expert import Expert
from .train import (
    METHODS,
    Data,
    Policy,
    ResumeError,
    make_blocks,
    read_checkpoint,
    run_record,
    slow_bf16,
    train,
    train_in_worker,
    training_seconds,
)

COLUMNS = {"expert": "Expert Controller", "hierarchical": "Hierarchical IALM",
           "acc_only": "Only Total Acceleration Constraint", "flat": "Both Constraints at Same Level",
           "lexalm": "lexalm defaults (ShiftAware)"}  # fmt: skip


def table(results: dict) -> str:
    names = [m for m in COLUMNS if m in results["methods"]]
    head = "| Method | " + " | ".join(COLUMNS[m] for m in names) + " |"
    rule = "|---" * (len(names) + 1) + "|"
    rate = "| Collision Rate (%) | " + " | ".join(
        f"{100 * results['methods'][m]['collision_rate']:.1f}%" for m in names
    )
    ci = "| 95% Wilson interval | " + " | ".join(
        "{:.1f}–{:.1f}".format(*(100 * x for x in results["methods"][m]["collision_ci95"])) for m in names
    )
    return "\n".join([head, rule, rate + " |", ci + " |"])


def write_history(histories: dict[str, list[dict]], path: Path) -> None:
    """One CSV row per method and outer iteration: the report's flat scalars (``level0/pedestrian/penalty``, ...)."""
    keys = sorted({k for rows in histories.values() for r in rows for k in r})
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, ["method", *keys])
        writer.writeheader()
        for method, rows in histories.items():
            writer.writerows({"method": method, **r} for r in rows)


def override(train_cfg: TrainConfig, items: list[str]) -> TrainConfig:
    """Apply ``FIELD=VALUE`` overrides to the training config (values parsed as the field's type)."""
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    changes = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in fields:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}")
        current = getattr(train_cfg, name)
        try:
            changes[name] = (
                tuple(int(v) for v in value.split(",")) if isinstance(current, tuple) else type(current)(value)
            )
        except ValueError:
            raise SystemExit(f"--set {item!r}: {name} takes a {type(current).__name__}, like {current!r}") from None
    try:
        return dataclasses.replace(train_cfg, **changes)
    except ValueError as err:
        raise SystemExit(f"--set: {err}") from None


@contextlib.contextmanager
def hold(out: Path) -> Iterator[None]:
    """Hold ``out`` for this run (an exclusive lock on ``out/.lock``, released when the process ends, even if it
    is killed): a second run into the same directory is refused instead of overwriting this one's files.

    The lock is the operating system's (``flock``) on the open file, not the file's existence: the empty file stays
    in ``out`` after the run and is harmless, and a killed run's lock goes with its process (never stale).
    """
    out.mkdir(parents=True, exist_ok=True)
    with (out / ".lock").open("a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SystemExit(
                f"another run is writing to {out}: a running process holds the lock on {out / '.lock'}. Wait for it "
                "to finish, or use another --out. (The lock is released when that process exits, even if it is "
                "killed, so it is never stale; the empty .lock file stays in the directory and need not be deleted.)"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def flat_penalties(data: Data, cfg: Config) -> str:
    """What the flat method's penalties are, with the numbers its report will show (``train.make_blocks``)."""
    blocks = {b.name: b for b in make_blocks("flat", data, cfg)}
    ped, acc = blocks["pedestrian"], blocks["total_acc"]
    n_b, n_a = ped.shape[0], acc.shape[0]
    gamma_b, gamma_a = ped.penalty(0), acc.penalty(0)
    if cfg.train.flat_normalization == "per_row":
        how = (f"pedestrian γ = {gamma_a:g}·n_B/n_A = {gamma_a:g}·{n_b}/{n_a} = {gamma_b:.4g} (flat_normalization="
               "per_row: under the mean reduction every row of either block weighs the same)")  # fmt: skip
    else:
        how = f"pedestrian γ = {gamma_b:g} (flat_normalization=per_block: each block weighs the same in total)"
    return f"flat: both blocks at priority 0, total_acc γ = {gamma_a:g}, {how}"


def write_text(path: Path, text: str) -> None:
    """Write ``path`` through a temporary file of this process's own, renamed over it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def positive_int(text: str) -> int:
    """An argparse type: an int of at least 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m examples.toy_car``."""
    ap = argparse.ArgumentParser(prog="python -m examples.toy_car", description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="quick", choices=["quick", "paper", "tiny"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=Path("toy_car_results"))
    ap.add_argument("--resume", action="store_true", help="continue from the per-outer-iteration checkpoints")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads per training process (1 is fastest for these small networks)")  # fmt: skip
    ap.add_argument("--jobs", type=positive_int, default=None, metavar="N",
                    help="train the methods in N worker processes at once, each leaving its checkpoint, which this "
                    "process then loads and evaluates (the same results as one after another; each worker logs a "
                    "line per outer iteration, no bar); default: the CPU cores this process may use, at most one "
                    "per method; 1: one after another in this process. Ignored under torchrun, whose ranks train "
                    "every method together")  # fmt: skip
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a training parameter, e.g. --set inner=500")  # fmt: skip
    bar = ap.add_mutually_exclusive_group()
    bar.add_argument("--progress", dest="progress", action="store_true",
                     help="a tqdm bar on stderr (the default when stderr is a terminal; with --jobs > 1 the "
                     "workers log lines instead)")  # fmt: skip
    bar.add_argument("--no-progress", dest="progress", action="store_false",
                     help="a log line per outer iteration instead of a bar (the default when stderr is not a "
                     "terminal, e.g. redirected to a log file)")  # fmt: skip
    ap.set_defaults(progress=None)
    ap.add_argument("--precision", choices=["fp32", "bf16"], default=None,
                    help="the network precision (= --set precision=...; bf16: autocast)")  # fmt: skip
    return ap


def main(argv: list[str] | None = None) -> dict:
    args = parser().parse_args(argv)
    if args.progress is None:  # as tqdm users expect: a bar for a terminal, lines for a log
        args.progress = sys.stderr.isatty()

    torch.set_num_threads(args.threads)
    world = int(os.environ.get("WORLD_SIZE", "1"))  # set by torchrun
    if world > 1 and not dist.is_initialized():
        if args.device == "cuda":  # one GPU per rank; nccl's object collectives need the current device set
            args.device = f"cuda:{os.environ.get('LOCAL_RANK', '0')}"
            torch.cuda.set_device(args.device)
        backend = "nccl" if args.device.startswith("cuda") else "gloo"
        dist.init_process_group(backend, timeout=datetime.timedelta(minutes=30))
    rank = dist.get_rank() if world > 1 else 0
    cfg = preset(args.preset)
    cfg = dataclasses.replace(
        cfg, train=override(cfg.train, args.set + ([f"precision={args.precision}"] if args.precision else []))
    )
    if cfg.train.ladder and "lexalm" not in args.methods:  # (it would change nothing, and be recorded)
        raise SystemExit(f"--set ladder={cfg.train.ladder}: it sets lexalm's default method, which --methods "
                         f"{' '.join(args.methods)} does not run")  # fmt: skip
    if cfg.train.precision == "bf16" and (why := slow_bf16(args.device)) is not None:
        warnings.warn(why, RuntimeWarning, stacklevel=1)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    with hold(out) if rank == 0 else contextlib.nullcontext():
        return run(args, cfg, out, world, rank)


def cores() -> int:
    """The CPU cores this process may run on: its affinity mask where the system has one, else every core."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else os.cpu_count() or 1


def jobs_for(requested: int | None, methods: list[str], world: int) -> int:
    """How many worker processes train the methods: ``requested`` (``None``: :func:`cores`), at most one per method;
    1 under torchrun (``world > 1``: the ranks train every method in turn, together)."""
    if world > 1:
        return 1
    return min(requested or cores(), len(methods))


def ckpt_path(out: Path, method: str, seed: int) -> Path:
    return out / f"ckpt-{method}-seed{seed}.pt"


def check_resumable(args: argparse.Namespace, cfg: Config, out: Path) -> None:
    """Every method's checkpoint in ``out`` read and checked (``train.read_checkpoint``) before any worker starts:
    the refusal a sequential run gives at that method's turn, given at once instead of after the others' training.

    Raises:
        SystemExit: naming the checkpoint, what is wrong and what to do.
    """
    for method in args.methods:
        ckpt = ckpt_path(out, method, args.seed)
        if ckpt.exists():
            try:
                read_checkpoint(ckpt, run_record(method, cfg, args.seed), "cpu")
            except ResumeError as err:
                raise SystemExit(str(err)) from None


@contextlib.contextmanager
def workers(args: argparse.Namespace, cfg: Config, out: Path, jobs: int) -> Iterator[dict[str, Future]]:
    """The methods' trainings, ``jobs`` at a time, each in a worker process (``train.train_in_worker``), or none
    (``jobs == 1``: they train in this process, in turn).

    Yields each method's future, done when its worker has written the finished checkpoint. The workers are spawned,
    not forked (a fork of a process running torch's threads can hang). On leaving, trainings not yet started are
    cancelled and running ones waited for.
    """
    if jobs == 1:
        yield {}
        return
    if args.resume:
        check_resumable(args, cfg, out)
    dataset = out / f"dataset-{args.preset}-seed{args.seed}"
    pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"))
    try:
        running = {}
        for m in args.methods:  # in this order the workers take them
            ckpt = ckpt_path(out, m, args.seed)
            running[m] = pool.submit(train_in_worker, m, cfg, args.seed, dataset, ckpt, args.resume, args.device,
                                     args.threads)  # fmt: skip
        yield running
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def trained(
    method: str, data: Data, cfg: Config, args: argparse.Namespace, out: Path, job: Future | None, log
) -> tuple[Policy, HierarchicalALM, list[dict]]:
    """``method``'s trained policy, ALM and history: trained here (``job`` None), or, once its worker's ``job`` is
    done, loaded from the finished checkpoint the worker left (``train(..., resume=True)`` takes no step then)."""
    ckpt = ckpt_path(out, method, args.seed)
    try:
        if job is None:
            return train(method, data, cfg, args.seed, ckpt=ckpt, resume=args.resume, progress=args.progress, log=log)
        job.result()  # the worker's exception, if it raised one
        return train(method, data, cfg, args.seed, ckpt=ckpt, resume=True, progress=False)
    except ResumeError as err:
        raise SystemExit(str(err)) from None


def datasets(args: argparse.Namespace, cfg: Config, out: Path, world: int, rank: int, log) -> tuple:
    """The training demonstrations, the held-out set (on ``args.device``) and the training :class:`Data`."""
    if world > 1 and rank > 0:
        dist.barrier()  # rank 0 builds the dataset caches first
    demos = load_or_generate(cfg, out / f"dataset-{args.preset}-seed{args.seed}", cfg.demos, args.seed, log)
    held = load_or_generate(cfg, out / f"heldout-{args.preset}-seed{args.seed}", cfg.heldout_demos,
                            args.seed + 10_000, log).to(args.device)  # fmt: skip
    if world > 1 and rank == 0:
        dist.barrier()
    return demos, held, Data.build(demos.to(args.device))


def expert_results(args: argparse.Namespace, cfg: Config, world: int, eval_seed: int, jobs: int) -> tuple:
    """The expert's rollouts (``{"expert": ...}``) and the results' head: the run's settings and the expert's row."""
    expert = Expert(cfg.expert, cfg.env, seed=eval_seed + 1, device=args.device)
    rollouts = {"expert": rollout(expert, cfg, eval_seed, device=args.device)}
    results = {
        "preset": args.preset,
        "seed": args.seed,
        "rollouts": cfg.rollouts,
        "event_probability": cfg.env.event_probability,
        "trigger_distance": cfg.env.trigger_distance,
        "train": dataclasses.asdict(cfg.train),
        "threads": args.threads,
        "jobs": jobs,
        "methods": {"expert": metrics(rollouts["expert"], cfg)},
    }
    req = required_deceleration(rollouts["expert"])
    results["required_deceleration"] = {
        "share_above_a_max": float((req > cfg.constraints.a_max).float().mean()),
        "quantiles_10_50_90": torch.quantile(req, torch.tensor([0.1, 0.5, 0.9])).tolist() if req.numel() else [],
    }
    results["world_size"] = world
    return rollouts, results


def evaluate(policy: Policy, report, hist: list[dict], held, cfg: Config, eval_seed: int, device: str) -> tuple:
    """A trained method's rollouts and its row of the results (metrics, held-out BC error, report, training time)."""
    policy.eval()
    ro = rollout(policy.act, cfg, eval_seed, device=device)
    m = metrics(ro, cfg)
    with torch.no_grad():
        m["bc_mse"] = float(policy.bc_loss(policy(held.get("observation"), standardized=True), held.get("action")))
    m["report"] = report.to_dict()
    m["train_seconds"] = training_seconds(hist)  # every sitting's (results["seconds"]: this process's only)
    return ro, m


def write_outputs(args: argparse.Namespace, cfg: Config, out: Path, results: dict, rollouts: dict, demos) -> None:
    """Table I on stdout; results.json, training_history.csv and the figures in ``out``."""
    print(table(results))
    write_text(out / "results.json", json.dumps(results, indent=1))
    caption = figures.run_caption(args.preset, args.seed, cfg.train.precision, args.set)
    if "hierarchical" in rollouts:
        figures.environment(rollouts["expert"], rollouts["hierarchical"], demos, cfg, out / "fig1_environment.png",
                            caption=caption)  # fmt: skip
    figures.acceleration_histograms(rollouts, cfg, out / "fig2_total_acceleration.png", caption=caption)
    figures.control_histograms(rollouts, out / "fig3_controls.png", caption=caption)
    write_history(results["history"], out / "training_history.csv")
    figures.training_curves(results["history"], out / "fig4_training_curves.png", caption=caption)


def run(args: argparse.Namespace, cfg: Config, out: Path, world: int, rank: int) -> dict:
    """The comparison into ``out``: dataset, expert, every method's training and evaluation, tables and figures."""
    t0 = time.perf_counter()
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if rank == 0 else (lambda msg: None)
    demos, held, data = datasets(args, cfg, out, world, rank, log)
    elapsed = time.perf_counter() - t0
    log(f"dataset: {data.n} steps, {data.ped_rows.numel()} with the pedestrian visible ({elapsed:.1f}s)")
    jobs = jobs_for(args.jobs, args.methods, world)
    if jobs > 1:
        log(f"training {', '.join(args.methods)} in {jobs} worker processes (--jobs {jobs}), a line per outer "
            "iteration each")  # fmt: skip
        if "flat" in args.methods:
            log(flat_penalties(data, cfg))
    eval_seed = args.seed + 20_000  # the same initial conditions and events for every method
    with workers(args, cfg, out, jobs) as running:
        rollouts, results = expert_results(args, cfg, world, eval_seed, jobs)  # while the workers train
        histories = {}
        for method in args.methods:
            if method == "flat" and jobs == 1:  # (with workers: said before they start)
                log(flat_penalties(data, cfg))
            policy, alm, hist = trained(method, data, cfg, args, out, running.get(method), log)
            report = alm.report()  # the same on every rank
            if rank > 0:
                continue
            rollouts[method], results["methods"][method] = evaluate(policy, report, hist, held, cfg, eval_seed,
                                                                    args.device)  # fmt: skip
            histories[method] = hist
            log(f"{method}: collision {100 * results['methods'][method]['collision_rate']:.1f}% "
                f"({time.perf_counter() - t0:.0f}s)\n{report}")  # fmt: skip
    if rank > 0:
        dist.destroy_process_group()
        return {}
    results["history"] = histories
    results["seconds"] = time.perf_counter() - t0
    write_outputs(args, cfg, out, results, rollouts, demos)
    log(f"results and figures in {out} ({time.perf_counter() - t0:.0f}s)")
    if world > 1:
        dist.destroy_process_group()
    return results


if __name__ == "__main__":
    main()
