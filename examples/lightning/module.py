"""A LightningModule whose optimizer is a HierarchicalALM.

Lightning's automatic optimization serves best: ``HierarchicalALM`` is a
``torch.optim.Optimizer``, so ``configure_optimizers`` returns it and Lightning
does what it does for any optimizer — ``zero_grad``, ``backward`` (with its
precision plugins and gradient clipping), ``step(closure)`` — and checkpoints
``optimizer.state_dict()``, which holds the base optimizer's state, the
multipliers and the outer counter, so a resumed ``Trainer`` continues exactly.
The only addition is the outer update, every ``inner`` steps, in
``on_train_batch_end``. (Manual optimization works too, but then the module
repeats what Lightning already does.)

The problem: least squares on a linear model, with every prediction capped
(an indexed block, one multiplier per sample, priority 0) and the mean
prediction asked to be 0 (a dense block, priority 1), which the caps and the
data make hard to meet together.
"""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import Dataset

from lexalm import ConstraintBlock, HierarchicalALM, cones


class Indexed(Dataset):
    """Samples with their row numbers (the multiplier rows of the indexed block)."""

    def __init__(self, x: torch.Tensor, y: torch.Tensor) -> None:
        self.x, self.y = x, y

    def __len__(self) -> int:
        return len(self.y)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, int]:
        return self.x[i], self.y[i], i


def make_data(n: int = 256, seed: int = 0) -> Indexed:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 4, generator=g)
    y = x @ torch.tensor([1.0, -1.0, 0.5, 2.0]) + 1.0 + 0.1 * torch.randn(n, generator=g)
    return Indexed(x, y)


class ConstrainedRegression(L.LightningModule):
    """Args: data (the whole training set, for the outer updates), inner (steps per outer iteration), cap."""

    def __init__(self, data: Indexed, inner: int = 20, cap: float = 2.0, lr: float = 0.05) -> None:
        super().__init__()
        self.data, self.inner, self.cap, self.lr = data, inner, cap, lr
        self.net = torch.nn.Linear(4, 1)

    def residuals(self, pred: torch.Tensor, index: torch.Tensor) -> dict:
        return {"cap": (pred - self.cap, index), "mean": pred.mean().reshape(1)}

    def configure_optimizers(self) -> HierarchicalALM:
        return HierarchicalALM(torch.optim.Adam(self.parameters(), lr=self.lr), [
            ConstraintBlock("cap", cones.Nonpositive(), priority=0, shape=(len(self.data),)),
            ConstraintBlock("mean", cones.Zero(), priority=1, shape=(1,)),
        ])  # fmt: skip

    def training_step(self, batch: tuple, batch_idx: int) -> torch.Tensor:
        x, y, index = batch
        pred = self.net(x).squeeze(-1)
        alm = self.optimizers().optimizer  # Lightning wraps it; the HierarchicalALM is inside
        return alm.lagrangian((pred - y).square().mean(), self.residuals(pred, index))

    def on_train_batch_end(self, outputs: object, batch: tuple, batch_idx: int) -> None:
        if self.global_step % self.inner:
            return
        alm = self.optimizers().optimizer
        with torch.no_grad():
            pred = self.net(self.data.x.to(self.device)).squeeze(-1)
        alm.update_multipliers(self.residuals(pred, torch.arange(len(self.data), device=self.device)))
        self.log_dict(alm.report().to_dict())  # flat scalars: any Lightning logger takes them
