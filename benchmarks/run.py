"""Run the benchmarks and print the table of benchmarks/README.md: ``python benchmarks/run.py``.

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

BASELINES = {"hand", "bare", "plain"}
TARGETS = {
    "tiny step": "lexalm overhead above hand <= 1/5 of Cooper's",
    "toy-car MLP step": "lexalm <= 1.03 x hand",
    "outer update, 320k + 20k indexed rows": "lexalm <= 1.5 x bare",
    "env: 2000 rollouts x 260 steps": "torchrl env <= 2 x plain loop",
}


def main() -> None:
    here = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.json"
        subprocess.run([sys.executable, "-m", "pytest", str(here), "-q", "--benchmark-only",
                        f"--benchmark-json={out}"], check=True)  # fmt: skip
        data = json.loads(out.read_text())
    groups: dict[str, dict[str, float]] = {}
    for b in data["benchmarks"]:
        impl = b["params"]["impl"] if b.get("params") else b["name"]
        groups.setdefault(b["group"], {})[impl] = b["stats"]["median"]
    cores = data["machine_info"].get("cpu", {}).get("count")
    threads = os.environ.get("LEXALM_BENCH_THREADS", "1")
    print(f"machine: {platform.machine()}, {cores} cores; torch {torch.__version__}, {threads} torch thread(s) "
          f"in the benchmarks; python {platform.python_version()}")  # fmt: skip
    print()
    print("| group | implementation | median | ratio to baseline | target |")
    print("|---|---|---|---|---|")
    for group, impls in groups.items():
        base = next((impls[k] for k in impls if k in BASELINES), None)
        for impl, median in impls.items():
            ratio = f"{median / base:.3f}" if base else "–"
            print(f"| {group} | {impl} | {median * 1e3:.3f} ms | {ratio} | {TARGETS.get(group, '')} |")
        if group == "tiny step" and {"hand", "lexalm", "cooper"} <= impls.keys():
            ours, theirs = impls["lexalm"] - impls["hand"], impls["cooper"] - impls["hand"]
            print(f"| {group} | overhead above hand | lexalm {ours * 1e6:.0f} µs, Cooper {theirs * 1e6:.0f} µs | – | |")


if __name__ == "__main__":
    main()
