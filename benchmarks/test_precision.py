"""The toy-car 4x512 MLP step (batch 2000, two indexed blocks, Adam) in float32 and under bfloat16 autocast,
eager and compiled, beside the machine's own matrix-product rate in both precisions, so that the table says how
close to the limit the step runs (``python benchmarks/run.py -k precision``).

Under bf16 only the network runs in bfloat16 (``torch.autocast``, AMX on this CPU); its output is cast back to
float32 before the residuals, the behaviour-cloning loss and the Lagrangian, as the toy car's ``--precision bf16``
does. The step's floating-point work: the forward pass is 2 x batch x (7*512 + 3*512*512 + 512*2) = 3.16 GFLOP,
the backward twice that, so one step is about 9.5 GFLOP (Adam's update of 0.8M parameters is negligible).
"""

from __future__ import annotations

import pytest
import torch

from benchmarks.test_overhead import BATCH, mlp_alm, mlp_setup

LAYERS = [(7, 512), (512, 512), (512, 512), (512, 512), (512, 2)]
STEP_FLOP = 3 * 2 * BATCH * sum(i * o for i, o in LAYERS)
MATMUL = 4096


def precision_step(bf16: bool, compiled: bool):
    net, opt, obs, target, v, index, vis = mlp_setup()
    alm = mlp_alm(opt)
    rows = vis.nonzero().squeeze(-1)

    def lagrangian():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred = net(obs)
        pred = pred.float()
        acc = pred[:, 0].square() + (v.square() / 0.3 * pred[:, 1]).square() - 6.25
        given = {"acc": (acc, index), "ped": (pred[rows, 0] + 2, index[rows])}
        return alm.lagrangian((pred - target).square().mean(), given)

    forward = torch.compile(lagrangian) if compiled else lagrangian

    def step():
        lag = forward()
        alm.zero_grad()
        lag.backward()
        alm.step()

    if compiled:
        step()  # compiles here, outside the timing
    return step


@pytest.mark.parametrize("impl", ["fp32", "bf16", "fp32 compiled", "bf16 compiled"])
def test_mlp_step_precision(benchmark, impl):
    size = "tiny" if benchmark.disabled else None
    if size:  # the smoke run: one untimed step of each
        precision_step(impl.startswith("bf16"), "compiled" in impl)()
        return
    step = precision_step(impl.startswith("bf16"), "compiled" in impl)
    benchmark.group = "toy-car MLP step, precision"
    benchmark.extra_info["flop"] = STEP_FLOP
    benchmark.pedantic(step, rounds=15, warmup_rounds=2)


@pytest.mark.parametrize("impl", ["fp32", "bf16"])
def test_matmul_rate(benchmark, impl):
    """A 4096 x 4096 matrix product: the rate one core reaches (the practical peak of the step's matmuls)."""
    n = 512 if benchmark.disabled else MATMUL
    dtype = torch.bfloat16 if impl == "bf16" else torch.float32
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    benchmark.group = "matrix product 4096^2, one core"
    benchmark.extra_info["flop"] = 2 * n**3
    benchmark.pedantic(lambda: a @ b, rounds=10, warmup_rounds=2)
