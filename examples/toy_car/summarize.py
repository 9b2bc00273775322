"""Tables over several runs: ``python -m examples.toy_car.summarize DIR/results.json [...]``.

Prints, per seed, the collision rate of every method (Table I's row) and the
secondary figures (collisions per event, total-acceleration violations, off-road
rate, BC error), as the markdown tables in the example's README. Runs of one
seed made separately (``--methods hierarchical``, ``--methods acc_only``, ...)
are read as one: see :func:`merge`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from .__main__ import COLUMNS


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m examples.toy_car.summarize")
    ap.add_argument("results", nargs="+", type=Path)
    ap.add_argument("--figure", type=Path, help="also draw the paper's Table I against these runs (a PNG)")
    ap.add_argument("--title", default="Collision rates: the paper's Table I and the measured seeds")
    args = ap.parse_args(argv)
    runs = merge([json.loads(p.read_text()) for p in args.results])
    names = [m for m in COLUMNS if all(m in r["methods"] for r in runs)]
    print("| seed | " + " | ".join(COLUMNS[m] for m in names) + " | ordering holds |")
    print("|---" * (len(names) + 2) + "|")
    for r in runs:
        rate = {m: r["methods"][m]["collision_rate"] for m in names}
        ok = rate.get("hierarchical", 1) == 0 and rate.get("acc_only", 0) > rate["expert"]
        ok = ok and rate.get("hierarchical", 1) < rate.get("flat", 0) < rate.get("acc_only", 0)
        cells = [f"{100 * rate[m]:.1f}%" for m in names]
        print(f"| {r['seed']} | " + " | ".join(cells) + f" | {'yes' if ok else 'no'} |")
    print()
    print("| seed | method | collisions per event | steps above 2.5 | mean / max excess | off road | BC MSE |")
    print("|---|---|---|---|---|---|---|")
    for r in runs:
        for m in names:
            x = r["methods"][m]
            bc = f"{x['bc_mse']:.3f}" if "bc_mse" in x else "–"
            excess = f"{x['acc_excess_mean']:.2f} / {x['acc_excess_max']:.2f}"
            share, off = 100 * x["acc_violation_step_share"], 100 * x["offroad_rate"]
            print(f"| {r['seed']} | {_named(r, m)} | {100 * x['collision_rate_event']:.1f}% of {x['events']} | "
                  f"{share:.2f}% | {excess} | {off:.1f}% | {bc} |")  # fmt: skip
    print()
    print("| method | collisions: mean over seeds, worst seed | off road: mean over seeds, worst seed |")
    print("|---|---|---|")
    for m in names:
        coll = {r["seed"]: 100 * r["methods"][m]["collision_rate"] for r in runs}
        off = {r["seed"]: 100 * r["methods"][m]["offroad_rate"] for r in runs}
        wc, wo = max(coll, key=coll.__getitem__), max(off, key=off.__getitem__)
        print(f"| {m} | {sum(coll.values()) / len(coll):.1f}%, seed {wc}: {coll[wc]:.1f}% | "
              f"{sum(off.values()) / len(off):.1f}%, seed {wo}: {off[wo]:.1f}% |")  # fmt: skip
    secs = [r["seconds"] for r in runs]
    print(f"\nwall time per seed (its runs' processes together): {min(secs):.0f}–{max(secs):.0f} s")
    for r in runs:  # every sitting of a resumed run; unknown for a checkpoint older than the per-iteration times
        t = {m: r["methods"][m].get("train_seconds") for m in names if m != "expert"}
        print(f"seed {r['seed']} training: " + ", ".join(f"{m} {_seconds(v)}" for m, v in t.items()))
    if args.figure is not None:
        from .figures import table_figure

        table_figure(runs, args.figure, args.title)


# what the runs of one seed must share to be one row of Table I: the same problem, data and evaluation
SAME = ("preset", "rollouts", "event_probability", "trigger_distance")


def merge(runs: list[dict]) -> list[dict]:
    """One run per seed, sorted by seed: the methods of every run of a seed together.

    A seed's runs must agree on ``SAME`` (else a ``ValueError`` names the seed and the field); a method that two
    of them report (the expert, which every run evaluates) must have the same figures in both (its counts exactly,
    its rates to 1e-9), else a ``ValueError``. A merged run's ``seconds`` is the sum of its runs', and
    ``precision`` maps each method to its run's training precision.
    """
    by_seed: dict[int, dict] = {}
    for run in runs:
        precision = run.get("train", {}).get("precision", "fp32")
        seed = run["seed"]
        if seed not in by_seed:
            methods = dict(run["methods"])
            by_seed[seed] = {**run, "methods": methods, "precision": dict.fromkeys(methods, precision)}
            continue
        into = by_seed[seed]
        for key in SAME:
            if into.get(key) != run.get(key):
                raise ValueError(f"seed {seed}: two runs differ in {key} ({into.get(key)!r} and {run.get(key)!r})")
        for m, figures in run["methods"].items():
            if m in into["methods"]:
                _check_same(seed, m, into["methods"][m], figures)
            else:
                into["methods"][m], into["precision"][m] = figures, precision
        into["seconds"] += run["seconds"]
    return [by_seed[s] for s in sorted(by_seed)]


def _check_same(seed: int, method: str, a: dict, b: dict) -> None:
    for key in sorted(a.keys() | b.keys()):
        x, y = a.get(key), b.get(key)
        same = x == y if not isinstance(x, float | list) else _close(x, y)
        if not same:
            raise ValueError(f"seed {seed}: two runs report {method} with different {key} ({x!r} and {y!r})")


def _close(x, y) -> bool:
    if isinstance(x, list) and isinstance(y, list):
        return len(x) == len(y) and all(_close(u, v) for u, v in zip(x, y, strict=True))
    return isinstance(y, float | int) and math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12)


def _seconds(value: float | None) -> str:
    return "unknown" if value is None else f"{value:.0f} s"


def _named(run: dict, method: str) -> str:
    """The method, with its training precision where the seed's methods were trained in different ones."""
    precision = run.get("precision", {})
    trained = {p for m, p in precision.items() if m != "expert"}
    return f"{method} ({precision[method]})" if len(trained) > 1 and method != "expert" else method


if __name__ == "__main__":
    main()
