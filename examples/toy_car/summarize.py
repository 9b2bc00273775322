"""Tables over several runs: ``python -m examples.toy_car.summarize DIR/results.json [...]``.

Prints, per seed, the collision rate of every method (Table I's row) and the
secondary figures (collisions per event, total-acceleration violations, off-road
rate, BC error), as the markdown tables in the example's README.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .__main__ import COLUMNS


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m examples.toy_car.summarize")
    ap.add_argument("results", nargs="+", type=Path)
    ap.add_argument("--figure", type=Path, help="also draw the paper's Table I against these runs (a PNG)")
    ap.add_argument("--title", default="Collision rates: the paper's Table I and the measured seeds")
    args = ap.parse_args(argv)
    runs = sorted((json.loads(p.read_text()) for p in args.results), key=lambda r: r["seed"])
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
            print(f"| {r['seed']} | {m} | {100 * x['collision_rate_event']:.1f}% of {x['events']} | "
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
    print(f"\nwall time per run: {min(secs):.0f}–{max(secs):.0f} s")
    if args.figure is not None:
        from .figures import table_figure

        table_figure(runs, args.figure, args.title)


if __name__ == "__main__":
    main()
