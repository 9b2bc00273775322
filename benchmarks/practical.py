"""A method at practical budgets on problems of every class, beside the paper's method and an oracle, against exact
answers (issue 33's measurement; the tables of docs/source/theory.rst).

``python benchmarks/practical.py [--method default|ialm|oracle] [--problems ...] [--loops ...] [--seeds 0 1 2]
[--outer N --inner N]``: every problem of ``practical_problems.py`` (the four of ``tests/practical.py`` and the
classes of issue 33's items 1, 2, 4, 5 and 6) under every loop of ``practical_runs.py`` (Adam constant and cosine,
AdamW, SGD with momentum at two rates, float32 LBFGS; ``NAME+idx``: outer updates over rows by index), one row per
problem, loop and seed: the largest row violation of each satisfiable level above the lowest infeasible one (target
<= 1e-3), that level's violation norm and the method's shift estimate against the exact least violation (within 10%;
where updates give rows by index, the report of every row's residuals; whether the report's interval holds it), the
objective against the exact one and against the oracle's on the same seed and loop (within 2%), the final statuses,
the first update from 10 on with a wrong definite status, and the largest multiplier per level, and whether an
``UnstableStepWarning`` came (a run that diverged should have had one first, one that did not none); then how many
runs meet each target, of the runs it applies to. The oracle (``--method oracle``) is the same loop and budget with a
plain ALM (``method=IALM()``, every penalty ``schedules.Constant(100)``) on the shifted, feasible problem (each
infeasible level's sets ``cones.Enlarged`` by the exact per-row shifts); the other methods run it too on each seed
and loop (``--oracle-cache FILE`` keeps its runs between invocations). The exact answers are cvxpy's, level by level.
One torch thread; 1-15 s a run (the MLP problems' 6000 steps are the slowest).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # (the toy car's KEY=VALUE parser of Ladder settings)
from practical_problems import CASES, Case, case
from practical_runs import LOOPS, OBJECTIVE_TOL, ORACLE_PENALTY, SHIFT_TOL, TOL, Run, loop, targets, train, truths

from examples.toy_car.config import ladder_settings
from lexalm import Ladder

DEFAULT_LOOPS = [*LOOPS, "adam+idx"]
LETTER = {"feasible": "F", "infeasible": "I", "not settled": "?", "unknown": "-"}
TARGETS = {
    "held": "levels above <= 1e-3",
    "violation": "lowest infeasible ||viol|| within 10%",
    "shift": "shift estimate within 10%",
    "interval": "interval holds the exact shift",
    "objective": "objective within 2% of exact",
    "vs oracle": "objective <= oracle + 2% (levels held)",
    "no wrong status": "no wrong status from update 10",
    "statuses right": "final statuses right",
    "warned first": "diverged: an unstable-step warning first, while finite",
    "no warning": "did not diverge: no unstable-step warning",
}


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    torch.set_num_threads(1)
    loops = [loop(name) for name in args.loops]
    cache, ladder = _Cache(args.oracle_cache, args.oracle_penalty), _ladder(args)
    shown = f" ({ladder!r})" if ladder is not None else ""
    print(f"method: {args.method}{shown}; seeds {args.seeds}; loops {', '.join(args.loops)}\n")
    _exact_table([case(name) for name in args.problems])
    print(_HEADER)
    start, runs = time.perf_counter(), []
    for name in args.problems:
        c = case(name)
        for lp in loops:
            for seed in args.seeds:
                oracle = cache.get(c, lp, seed, args.outer, args.inner)
                run = oracle if args.method == "oracle" else train(c, args.method, lp, seed, args.outer, args.inner,
                                                                   ladder=ladder)  # fmt: skip
                runs.append((c, run, oracle))
                print(_row(c, run, oracle), flush=True)
    cache.save()
    print(f"\n({time.perf_counter() - start:.0f} s, torch {torch.__version__}, 1 thread)\n")
    _summary(runs, args.method)
    if args.json:
        Path(args.json).write_text(json.dumps([asdict(r) for _, r, _ in runs], indent=1))


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", choices=["default", "ialm", "oracle"], default="default",
                    help="lexalm's default, the paper's IALM (its default schedules), or the oracle")  # fmt: skip
    ap.add_argument("--problems", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--loops", nargs="+", default=DEFAULT_LOOPS, help=f"of {sorted(LOOPS)}, each optionally +idx")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--outer", type=int, default=None, help="outer iterations (default: the problem's, 30)")
    ap.add_argument("--inner", type=int, default=None,
                    help="steps an inner loop (default: the problem's, 200; logistic-fair: one epoch, 20)")  # fmt: skip
    ap.add_argument("--oracle-penalty", type=float, default=ORACLE_PENALTY, help="the oracle's constant penalty")
    ap.add_argument("--oracle-cache", default=None, help="a JSON file keeping the oracle's runs between invocations")
    ap.add_argument("--json", default=None, help="write every run's figures to this JSON file")
    ap.add_argument("--ladder", nargs="+", default=None, metavar="KEY=VALUE",
                    help="the default's inexact regime lexalm.Ladder with these settings (e.g. growth=1)")  # fmt: skip
    return ap


def _ladder(args: argparse.Namespace) -> Ladder | None:
    """The ``--ladder`` settings' :class:`lexalm.Ladder` (None: the default's own)."""
    if args.ladder is None:
        return None
    if args.method != "default":
        sys.exit("--ladder sets the default method's inexact regime: use it with --method default")
    try:  # (the toy car's --set ladder=... parser: true/false a bool, an integer an int, another a float)
        return Ladder(**ladder_settings(",".join(args.ladder)))
    except ValueError as err:
        sys.exit(f"--{err}")


class _Cache:
    """The oracle's runs by problem, loop, seed and budget (deterministic: one run each), optionally on disk."""

    def __init__(self, path: str | None, penalty: float) -> None:
        self.path, self.penalty = Path(path) if path else None, penalty
        self.runs = json.loads(self.path.read_text()) if self.path and self.path.exists() else {}

    def get(self, c: Case, lp, seed: int, outer: int | None, inner: int | None) -> Run:
        key = f"{c.name}|{lp.name}|{seed}|{outer or c.outer}|{inner or c.inner}|{self.penalty:g}"
        if key not in self.runs:
            self.runs[key] = asdict(train(c, "oracle", lp, seed, outer, inner, self.penalty))
        saved = dict(self.runs[key])
        saved["interval"] = tuple(saved["interval"])
        return Run(**saved)

    def save(self) -> None:
        if self.path:
            self.path.write_text(json.dumps(self.runs, indent=1))


def _exact_table(cases: list[Case]) -> None:
    print("| problem | levels (rows) | exact: feasible levels | lowest infeasible level's least violation | "
          "exact objective |\n|---|---|---|---|---|")  # fmt: skip
    for c in cases:
        e = c.exact
        rows = " / ".join("+".join(f"{n} {m}" for n, _, m in lv) for lv in c.levels)
        feasible = ", ".join(LETTER["feasible" if f else "infeasible"] for f in e.feasible)
        low = e.lowest_infeasible
        print(f"| {c.name} | {rows} | {feasible} | {e.violations[low]:.5g} (level {low}) | {e.objective:.6g} |")
    print()


_HEADER = (
    "| problem | loop | seed | levels above: max row violation (<= 1e-3) | lowest infeasible: ||viol|| vs exact "
    "(10%) | shift estimate vs exact (10%) [interval] | objective vs exact (2%) | vs oracle (+2%) | statuses "
    "(truth) | wrong from 10 | max abs λ per level | s |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def _row(c: Case, run: Run, oracle: Run) -> str:
    e, v = c.exact, c.exact.violations[c.exact.lowest_infeasible]
    head = f"| {c.name} | {run.loop} | {run.seed} | "
    statuses = ",".join(LETTER[s] for s in run.statuses) or "none"
    truth = ",".join(LETTER[s] for s in truths(c, run.method))
    if run.diverged:
        finite = "the Lagrangian still finite" if run.warned_finite else "at a non-finite Lagrangian"
        said = f"warned in the inner loop before update {run.warned}, {finite}" if run.warned else "no warning before"
        return (head + f"✗ diverged {run.diverged} ({said}) |" + " |" * 4
                + f" {statuses} ({truth}) | | | {run.seconds:.1f} |")  # fmt: skip
    t = targets(run, c, oracle)
    mark = {True: "✓", False: "✗", None: ""}
    mine = run.method != "oracle"
    floor = mine and not t["held"] and oracle.diverged is None and not targets(oracle, c, None)["held"]
    too = " (oracle too)" if floor else ""
    above = " / ".join(f"{a:.1e}" for a in run.above) or "none above"
    shift = f"{_pct(run.shift / v - 1)} {mark[t['shift']]} [{'∋' if t['interval'] else '∌'}]" if mine else "—"
    vs = f"{_pct(run.objective / oracle.objective - 1)} {mark[t['vs oracle']]}" if mine else "—"
    vs = "oracle diverged" if mine and oracle.diverged else vs
    warned = "" if run.warned is None else f" ⚠ unstable-step warning before update {run.warned}"
    return (head + f"{above} {mark[t['held']]}{too} | {_pct(run.violation / v - 1)} {mark[t['violation']]} | "
            f"{shift} | {_pct(run.objective / e.objective - 1)} {mark[t['objective']]} | {vs} | "
            f"{statuses} ({truth}){warned} | {'—' if run.wrong_at is None else f'at {run.wrong_at}'} | "
            f"{' / '.join(f'{x:.3g}' for x in run.max_lambda)} | {run.seconds:.1f} |")  # fmt: skip


def _pct(x: float) -> str:
    if x != x:
        return "nan"
    return f"{100 * x:+.1f}%" if abs(x) < 10 else (">+999%" if x > 0 else "<-999%")


def _summary(runs: list[tuple[Case, Run, Run]], method: str) -> None:
    """How many runs meet each target, per method (the oracle's are the runs beside them)."""
    print(f"targets: levels above <= {TOL:g}, shift {SHIFT_TOL:.0%}, objective {OBJECTIVE_TOL:.0%}; the oracle's "
          "statuses are read against its shifted problem (every level feasible)\n")  # fmt: skip
    print("| method | runs | diverged | " + " | ".join(TARGETS.values()) + " |")
    print("|---" * (len(TARGETS) + 3) + "|")
    rows = [("oracle", [(c, o, None) for c, _, o in runs])]
    if method != "oracle":
        rows.insert(0, (method, runs))
    for name, group in rows:
        met = [targets(r, c, o) for c, r, o in group]
        counts = [_count([m[k] for m in met]) for k in TARGETS]
        diverged = sum(r.diverged is not None for _, r, _ in group)
        print(f"| {name} | {len(group)} | {diverged} | " + " | ".join(counts) + " |")


def _count(met: list[bool | None]) -> str:
    """How many runs meet a target, of those it applies to (``None``: not applicable)."""
    applies = [m for m in met if m is not None]
    return f"{sum(applies)}/{len(applies)}" if applies else "—"


if __name__ == "__main__":
    main()
