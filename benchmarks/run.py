"""Run the benchmarks and print the tables of benchmarks/README.md: ``python benchmarks/run.py [PYTEST ARGS]``.

Extra arguments go to pytest (``-k convergence`` runs one file's benchmarks).

Medians of each benchmark, and the ratio of each implementation to the group's baseline (the hand-written
loop, the bare tensor expression, the plain torch loop), all measured side by side in one run.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

BASELINES = {"hand", "bare", "plain", "fp32", "dense", "unchecked", "index_copy_"}
TARGETS = {
    "tiny step": "lexalm overhead above hand <= 1/5 of Cooper's",
    "toy-car MLP step": "lexalm <= 1.03 x hand",
    "outer update, 320k + 20k indexed rows": "lexalm <= 1.5 x bare",
    "env: 2000 rollouts x 260 steps": "torchrl env <= 2 x plain loop",
    "1e6 rows: one dense update, or 1000 chunks of 1000": "a chunk costs its rows: 1e7-row table <= 1.3 x 1e6-row",
    "100 three-level ALMs built": "checked <= 3 x unchecked",
}


def main() -> None:
    here = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        done = subprocess.run([sys.executable, "-m", "pytest", str(here), "-q", "--benchmark-only",
                               f"--benchmark-json={out}", *sys.argv[1:]], capture_output=True, text=True)  # fmt: skip
        if done.returncode != 0:
            sys.exit(done.stdout + done.stderr)
        data = json.loads(out.read_text())
    print_tables(data)


def print_tables(data: dict) -> None:
    """The tables of benchmarks/README.md from a pytest-benchmark JSON report."""
    groups: dict[str, dict[str, float]] = {}
    flop: dict[tuple[str, str], float] = {}
    convergence = [b["extra_info"] for b in data["benchmarks"] if b["group"] == "convergence"]
    toy = [b["extra_info"] for b in data["benchmarks"] if b["group"] == "toy car per schedule"]
    for b in data["benchmarks"]:
        if b["group"] in ("convergence", "toy car per schedule"):
            continue
        impl = b["params"]["impl"] if b.get("params") else b["name"]
        groups.setdefault(b["group"], {})[impl] = b["stats"]["median"]
        if "flop" in b.get("extra_info", {}):
            flop[b["group"], impl] = b["extra_info"]["flop"]
    cores = data["machine_info"].get("cpu", {}).get("count")
    threads = os.environ.get("LEXALM_BENCH_THREADS", "1")
    print(f"machine: {platform.machine()}, {cores} cores; torch {torch.__version__}, {threads} torch thread(s) "
          f"in the benchmarks; python {platform.python_version()}")  # fmt: skip
    rows = []
    for group, impls in groups.items():
        base = next((impls[k] for k in impls if k in BASELINES), None)
        for impl, median in impls.items():
            ratio = f"{median / base:.3f}" if base else "–"
            rate = f" ({flop[group, impl] / median / 1e9:.0f} GFLOP/s)" if (group, impl) in flop else ""
            rows.append([group, impl, f"{median * 1e3:.3f} ms{rate}", ratio, TARGETS.get(group, "")])
        if group == "toy-car MLP step" and {"lexalm", "lexalm compiled"} <= impls.keys():
            ratio = impls["lexalm compiled"] / impls["lexalm"]
            rows.append([group, "torch.compile / eager", f"{ratio:.3f}", "–", "reported"])
        if group.startswith("toy-car MLP: an outer update") and {"lexalm", "lexalm default"} <= impls.keys():
            ratio = impls["lexalm default"] / impls["lexalm"]
            rows.append([group, "lexalm default / lexalm (its probe)", f"{ratio:.3f}", "–", "reported"])
        if group == "tiny step" and {"hand", "lexalm", "cooper"} <= impls.keys():
            ours, theirs = impls["lexalm"] - impls["hand"], impls["cooper"] - impls["hand"]
            rows.append(
                [group, "overhead above hand", f"lexalm {ours * 1e6:.0f} µs, Cooper {theirs * 1e6:.0f} µs", "–", ""]
            )
    _table(["group", "implementation", "median", "ratio to baseline", "target"], rows)
    if convergence:
        header = ["problem", "schedule (high → low)", "outer iterations from which the error stays within 1e-2",
                  "1e-4", "1e-6", "error at the budget"]  # fmt: skip
        rows = [
            [
                c["problem"],
                c["schedule"].replace(" | ", ", "),
                c["0.01"],
                c["0.0001"],
                c["1e-06"],
                f"{c['final_error']:.2e}",
            ]
            for c in convergence
        ]
        _table(header, rows)
    if toy:
        header = ["toy car, hierarchical, schedule", "collisions", "steps above 2.5", "mean excess", "off road",
                  "B max violation (train)", "A violation norm (train)"]  # fmt: skip
        rows = [
            [
                t["schedule"],
                f"{100 * t['collision_rate']:.1f}%",
                f"{100 * t['acc_violation_step_share']:.2f}%",
                f"{t['acc_excess_mean']:.2f}",
                f"{100 * t['offroad_rate']:.1f}%",
                f"{t['pedestrian_violation_max']:.3f}",
                f"{t['total_acc_violation_norm']:.1f}",
            ]
            for t in toy
        ]
        _table(header, rows)


def _table(header: list[str], rows: list[list]) -> None:
    """A markdown table, after a blank line."""
    print()
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(str(v) for v in row) + " |")


if __name__ == "__main__":
    main()
