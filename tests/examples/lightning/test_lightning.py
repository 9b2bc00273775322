"""examples/lightning: HierarchicalALM as a LightningModule's optimizer; a resumed Trainer continues exactly."""

from __future__ import annotations

import pytest
import torch

L = pytest.importorskip("lightning")
from torch.utils.data import DataLoader  # noqa: E402

from examples.lightning.module import ConstrainedRegression, make_data  # noqa: E402
from lexalm import HierarchicalALM  # noqa: E402


def fit(epochs, ckpt=None, save=None):
    """Train ``epochs`` epochs of 4 steps; ``save``: a checkpoint path written when fit ends."""
    torch.manual_seed(0)
    data = make_data()
    model = ConstrainedRegression(data)
    trainer = L.Trainer(max_epochs=epochs, logger=False, enable_progress_bar=False, enable_model_summary=False,
                        enable_checkpointing=False, accelerator="cpu")  # fmt: skip
    trainer.fit(model, DataLoader(data, batch_size=64), ckpt_path=ckpt)
    if save is not None:
        trainer.save_checkpoint(save)
    return model, model.optimizers().optimizer


def test_lightning_fit_runs_the_alm_s_outer_updates():
    model, alm = fit(25)  # 100 steps
    assert isinstance(alm, HierarchicalALM) and alm.outer_iteration == 100 // model.inner
    assert alm.multipliers("cap").abs().max() > 0  # the caps bind: the test can fail


def test_a_resumed_trainer_continues_exactly(tmp_path):
    """Stopped after 13 epochs (52 steps: inside the third inner loop), resumed to 50: bit for bit the same."""
    full_model, full = fit(50)
    fit(13, save=tmp_path / "epoch13.ckpt")
    model, alm = fit(50, ckpt=str(tmp_path / "epoch13.ckpt"))
    assert alm.outer_iteration == full.outer_iteration == 10
    assert torch.equal(alm.multipliers("cap"), full.multipliers("cap"))
    assert torch.equal(alm.multipliers("mean"), full.multipliers("mean"))
    for a, b in zip(model.parameters(), full_model.parameters()):
        assert torch.equal(a, b)
    assert alm.penalty("mean") == full.penalty("mean")
