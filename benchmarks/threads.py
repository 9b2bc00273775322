"""Torch threads for a small problem: ``python benchmarks/threads.py``.

The quickstart's step (a 1-64-1 MLP on 201 points, two blocks; lexalm's defaults) timed with 1 and 2 torch threads,
alternating, on a quiet machine and with one other process busy on a core (a pure-Python loop this script starts
and stops). The figure of docs/source/api.rst.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import time

import torch

from lexalm import ConstraintBlock, HierarchicalALM, cones


def step_ms(threads: int, steps: int = 400) -> float:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    x = torch.linspace(-2, 2, 201).unsqueeze(1)
    y = torch.sin(2 * x).squeeze(1)
    floor = (x.squeeze(1) >= 0.5) & (x.squeeze(1) <= 1.0)
    model = torch.nn.Sequential(torch.nn.Linear(1, 64), torch.nn.Tanh(), torch.nn.Linear(64, 1))
    alm = HierarchicalALM(torch.optim.Adam(model.parameters(), lr=3e-3), [
        ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(201,)),
        ConstraintBlock("floor", cones.Nonnegative(), priority=1, shape=(int(floor.sum()),))])  # fmt: skip
    start = time.perf_counter()
    for _ in range(steps):
        f = model(x).squeeze(1)
        lag = alm.lagrangian((f - y).square().mean(), {"cap": f - 0.5, "floor": f[floor] - 0.8})
        alm.zero_grad()
        lag.backward()
        alm.step()
    return (time.perf_counter() - start) / steps * 1e3


def medians(rounds: int = 3) -> dict[int, float]:
    times: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(rounds):
        for threads in (1, 2):
            times[threads].append(step_ms(threads))
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    default = torch.get_num_threads()
    quiet = medians()
    busy_process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        busy = medians()
    finally:
        busy_process.kill()
        busy_process.wait()
    for name, m in (("quiet", quiet), ("one other process busy", busy)):
        print(f"{name}: 1 thread {m[1]:.2f} ms/step, 2 threads {m[2]:.2f} ms/step ({m[2] / m[1]:.1f}x)")
    print(f"(torch {torch.__version__}; torch's default here: {default} threads)")


if __name__ == "__main__":
    main()
