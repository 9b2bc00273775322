"""Train the constrained regression with Lightning and print the report: ``python -m examples.lightning``."""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import DataLoader

from .module import ConstrainedRegression, make_data


def main(steps: int = 400, batch: int = 64) -> ConstrainedRegression:
    torch.manual_seed(0)
    data = make_data()
    model = ConstrainedRegression(data)
    trainer = L.Trainer(max_steps=steps, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False)  # fmt: skip
    trainer.fit(model, DataLoader(data, batch_size=batch))
    print(model.optimizers().optimizer.report())
    return model


if __name__ == "__main__":
    main()
