"""
The toy car: four methods, small
================================

The paper's experiment at a size that runs in the docs build: the torchrl
environment, the expert dataset, the paper's three methods (``method=IALM()``)
and lexalm's defaults on the hierarchical method's blocks (``lexalm``), all
through ``HierarchicalALM``, and their figures. The full comparison (2000 rollouts, 15 × 1000 steps per
method) is ``python -m examples.toy_car``: one seed per run (``--seed``,
default 0); the README's results repeat it for eight seeds (``--seed 0`` to
``--seed 7``), see ``examples/toy_car/README.md`` for them.
"""

import dataclasses
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import torch

from examples.toy_car import figures
from examples.toy_car.config import preset
from examples.toy_car.dataset import load_or_generate
from examples.toy_car.env import total_acceleration
from examples.toy_car.evaluate import metrics, rollout
from examples.toy_car.expert import Expert
from examples.toy_car.train import METHODS, Data, train

torch.set_num_threads(1)
base = preset("quick")
cfg = dataclasses.replace(base, demos=200, rollouts=400,
                          train=dataclasses.replace(base.train, hidden=(64, 64), outer=6, inner=250))  # fmt: skip
out = Path(tempfile.mkdtemp())

# %%
# The dataset: expert rollouts in torchrl's TED layout, cached with memmap.
demos = load_or_generate(cfg, out / "dataset", cfg.demos, seed=0)
data = Data.build(demos)
print(f"{data.n} steps, {data.ped_rows.numel()} with the pedestrian visible")

# %%
# Train the four methods, evaluate them and the expert on the same rollouts.
rollouts = {"expert": rollout(Expert(cfg.expert, cfg.env, seed=1), cfg, seed=7)}
for method in METHODS:
    policy, alm, _ = train(method, data, cfg, seed=0, progress=False)
    rollouts[method] = rollout(policy.act, cfg, seed=7)
    print(method, alm.report(), sep="\n")
for name, ro in rollouts.items():
    m = metrics(ro, cfg)
    print(f"{name:12s} collisions {100 * m['collision_rate']:5.1f}% of {cfg.rollouts} rollouts "
          f"({100 * m['collision_rate_event']:.0f}% of {m['events']} events)")  # fmt: skip

# %%
# Fig. 1 and Fig. 2 of the paper, from these runs.
caption = "the quick preset shrunk (64×64 MLP, 6 × 250 steps, 200 demonstrations), seed 0"
figures.environment(rollouts["expert"], rollouts["hierarchical"], demos, cfg, out / "fig1.png", caption=caption)
plt.figure(figsize=(10, 4))
plt.imshow(plt.imread(out / "fig1.png"))
plt.axis("off")
acc = {k: total_acceleration(v["action"], v["state"], cfg.env.wheelbase).flatten() for k, v in rollouts.items()}
fig, axes = plt.subplots(1, len(METHODS), figsize=(4 * len(METHODS), 3.2), sharey=True)
for ax, method in zip(axes, METHODS, strict=True):
    ax.hist(acc["expert"], bins=50, alpha=0.5, label="expert")
    ax.hist(acc[method], bins=50, alpha=0.5, label=method)
    ax.axvline(2.5, color="k", ls="--")
    ax.set_yscale("log")
    ax.set_title(figures.LABELS[method])
    ax.legend()
fig.tight_layout()
