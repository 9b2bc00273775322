"""``python -m examples.toy_car --jobs N``: the methods trained in N worker processes give the results of training
them one after another."""

import csv
import json

import pytest
import torch

from examples.toy_car import __main__ as cli
from examples.toy_car import train as train_module
from examples.toy_car.config import preset
from examples.toy_car.dataset import load_or_generate
from examples.toy_car.train import METHODS, Batches, Data, train

TINY = preset("tiny")
FIGURES = ("fig1_environment.png", "fig2_total_acceleration.png", "fig3_controls.png", "fig4_training_curves.png")


def untimed(results: dict) -> dict:
    """``results`` without what depends on the clock or on --jobs itself: the run's and every iteration's seconds."""
    out = {k: v for k, v in results.items() if k not in ("seconds", "jobs")}
    out["methods"] = {m: {k: v for k, v in r.items() if k != "train_seconds"} for m, r in results["methods"].items()}
    out["history"] = {m: [{k: v for k, v in h.items() if k != "seconds"} for h in rows]
                      for m, rows in results["history"].items()}  # fmt: skip
    return out


def history_rows(path) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(path.open())]


def test_two_jobs_give_the_results_of_one(tmp_path, capfd):
    """Every number of results.json (collision rates, bc_mse, the reports, the histories), the history CSV and the
    four figures, byte for byte, are those of the sequential run; each worker's lines name its method."""
    one, two = tmp_path / "one", tmp_path / "two"
    cli.main(["--preset", "tiny", "--out", str(one), "--no-progress", "--jobs", "1"])
    capfd.readouterr()
    cli.main(["--preset", "tiny", "--out", str(two), "--no-progress", "--jobs", "2"])
    err = capfd.readouterr().err
    first, second = (json.loads((d / "results.json").read_text()) for d in (one, two))
    assert (first["jobs"], second["jobs"]) == (1, 2)
    assert list(second["methods"]) == ["expert", *METHODS]  # the sequential order
    for m in METHODS:
        assert second["methods"][m]["collision_rate"] == first["methods"][m]["collision_rate"]
        assert second["methods"][m]["bc_mse"] == first["methods"][m]["bc_mse"]
        assert second["methods"][m]["report"] == first["methods"][m]["report"]
        assert second["methods"][m]["train_seconds"] > 0  # the worker's time, from its checkpoint
    assert untimed(second) == untimed(first)
    assert history_rows(two / "training_history.csv") == history_rows(one / "training_history.csv")
    for fig in FIGURES:
        assert (two / fig).read_bytes() == (one / fig).read_bytes(), fig
    assert "in 2 worker processes (--jobs 2)" in err
    for m in METHODS:  # each worker's lines, in its order, prefixed with its method
        assert [line.split(",")[0] for line in err.splitlines() if line.startswith(f"{m}: outer ")] == [
            f"{m}: outer {i}/{TINY.train.outer}" for i in range(1, TINY.train.outer + 1)
        ]


def test_a_finished_checkpoint_is_loaded_without_a_step(tmp_path, monkeypatch):
    """What the main process does with a worker's checkpoint: ``train(..., resume=True)`` restores the finished run
    (parameters, multipliers, history, the random state training ended in) and takes no step, writing nothing."""
    data = Data.build(load_or_generate(TINY, tmp_path / "ds", TINY.demos, seed=0))
    ckpt = tmp_path / "ckpt.pt"
    policy, alm, hist = train("flat", data, TINY, seed=0, ckpt=ckpt, progress=False)
    rng, saved = torch.get_rng_state(), ckpt.read_bytes()

    def no_step(*args, **kwargs):
        raise AssertionError("a finished run took a step")

    monkeypatch.setattr(Batches, "step_loss", no_step)
    monkeypatch.setattr(train_module, "outer_update", no_step)
    torch.manual_seed(123)  # another random state: the load must restore the one training ended in
    loaded, alm_loaded, hist_loaded = train("flat", data, TINY, seed=0, ckpt=ckpt, resume=True, progress=False)
    for p, q in zip(policy.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(p, q)
    for name in ("pedestrian", "total_acc"):
        assert torch.equal(alm.multipliers(name), alm_loaded.multipliers(name))
    assert alm_loaded.outer_iteration == TINY.train.outer and hist_loaded == hist
    assert alm_loaded.report().to_dict() == alm.report().to_dict()
    assert torch.equal(torch.get_rng_state(), rng)
    assert ckpt.read_bytes() == saved


def test_jobs_default_to_the_cores_at_most_one_per_method(monkeypatch):
    monkeypatch.setattr(cli.os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert cli.jobs_for(None, list(METHODS), world=1) == 3
    monkeypatch.setattr(cli.os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    assert cli.jobs_for(None, list(METHODS), world=1) == len(METHODS) == 4
    assert cli.jobs_for(None, ["acc_only"], world=1) == 1
    assert cli.jobs_for(2, list(METHODS), world=1) == 2
    assert cli.jobs_for(3, list(METHODS), world=2) == 1  # torchrun: the ranks train every method together


def test_jobs_below_one_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--preset", "tiny", "--out", str(tmp_path), "--jobs", "0"])
    assert exit_info.value.code == 2 and "--jobs: must be at least 1, got 0" in capsys.readouterr().err


def test_a_bad_checkpoint_is_refused_before_any_worker_trains(tmp_path):
    """With --resume, every checkpoint is checked first: the refusal comes at once, not after the other methods'
    training, and no worker has written anything."""
    (tmp_path / "ckpt-flat-seed0.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match=r"ckpt-flat-seed0.pt cannot be read .* delete it, or run without --resume"):
        cli.main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--jobs", "2", "--resume"])
    assert sorted(p.name for p in tmp_path.glob("ckpt-*")) == ["ckpt-flat-seed0.pt"]
    assert not (tmp_path / "results.json").exists()
