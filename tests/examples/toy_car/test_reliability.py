"""The toy car's files on disk: checkpoints of another run, unreadable checkpoints, two runs into one --out,
broken dataset caches. Each test failed before its fix."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import pytest
import torch

from examples.toy_car.__main__ import main
from examples.toy_car.config import preset
from examples.toy_car.dataset import load_or_generate
from examples.toy_car.train import Data, train

TINY = preset("tiny")


def with_train(cfg, **changes):
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    return Data.build(load_or_generate(TINY, root / "ds", TINY.demos, seed=0))


# ---------------------------------------------------------------- 4. checkpoints of another run
@pytest.mark.parametrize(
    "method, cfg, seed, word",
    [
        ("flat", TINY, 0, "method"),  # ckpt-hierarchical copied over ckpt-flat
        ("hierarchical", TINY, 1, "seed"),
        ("hierarchical", with_train(TINY, lr=0.5), 0, "lr"),
        ("hierarchical", with_train(TINY, schedule="polynomial"), 0, "schedule"),
        ("hierarchical", with_train(TINY, inner=7), 0, "inner"),
        ("hierarchical", with_train(TINY, ped_sampling="stratified"), 0, "ped_sampling"),
        ("hierarchical", with_train(TINY, outer=1), 0, "outer"),  # fewer outer iterations than it already has
        ("hierarchical", dataclasses.replace(TINY, demos=21), 0, "demos"),  # another dataset
    ],
)
def test_resume_refuses_a_checkpoint_of_another_run(tmp_path, data, method, cfg, seed, word):
    ckpt = tmp_path / "ckpt.pt"
    train("hierarchical", data, TINY, seed=0, ckpt=ckpt, progress=False)
    before = ckpt.read_bytes()
    with pytest.raises(ValueError, match=rf"{re.escape(str(ckpt))}.*{word}"):
        train(method, data, cfg, seed=seed, ckpt=ckpt, resume=True, progress=False)
    assert ckpt.read_bytes() == before


def test_a_resume_may_extend_the_run_s_outer_iterations(tmp_path, data):
    ckpt = tmp_path / "ckpt.pt"
    train("hierarchical", data, TINY, seed=0, ckpt=ckpt, progress=False)
    longer = with_train(TINY, outer=TINY.train.outer + 1)
    _, alm, hist = train("hierarchical", data, longer, seed=0, ckpt=ckpt, resume=True, progress=False)
    assert alm.outer_iteration == len(hist) == TINY.train.outer + 1
    saved = torch.load(ckpt, weights_only=True)
    assert saved["run"]["train"]["outer"] == TINY.train.outer + 1 and len(saved["history"]) == TINY.train.outer + 1


def test_cli_records_the_configuration_of_a_resumed_run_only_if_it_matches(tmp_path):
    main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--methods", "acc_only"])
    with pytest.raises(SystemExit, match="lr"):
        main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--methods", "acc_only", "--resume",
              "--set", "lr=0.01"])  # fmt: skip
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["train"]["lr"] == TINY.train.lr  # results.json still describes the run that made it


# ---------------------------------------------------------------- 8. unreadable checkpoints
@pytest.mark.parametrize("content", [b"", b"\x00\x01garbage" * 10, "truncated"], ids=["empty", "random", "truncated"])
def test_an_unreadable_checkpoint_s_error_names_the_file_with_a_fix(tmp_path, data, content):
    ckpt = tmp_path / "ckpt.pt"
    if content == "truncated":
        train("hierarchical", data, TINY, seed=0, ckpt=ckpt, progress=False)
        content = ckpt.read_bytes()[: len(ckpt.read_bytes()) // 2]
    ckpt.write_bytes(content)
    with pytest.raises(ValueError, match=rf"{re.escape(str(ckpt))}.*(delete it|without --resume)"):
        train("hierarchical", data, TINY, seed=0, ckpt=ckpt, resume=True, progress=False)


# ---------------------------------------------------------------- 9. two runs into one --out
def test_a_second_run_into_the_same_out_is_refused_while_the_first_holds_it(tmp_path):
    from examples.toy_car.__main__ import hold

    with hold(tmp_path), pytest.raises(SystemExit, match="another run"):
        main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--methods", "acc_only"])
    main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--methods", "acc_only"])  # released
    assert not list(tmp_path.rglob("*.tmp")), "a temporary file was left behind"


def test_the_lock_refusal_truly_says_a_killed_run_frees_the_lock(tmp_path):
    """The message names the lock file and says what a user finding it needs to know; and what it says holds: a
    run killed with SIGKILL (no cleanup) leaves the file but not the lock, so the next run proceeds."""
    import signal
    import subprocess
    import sys

    from examples.toy_car.__main__ import hold

    holder = ("import sys, time; from pathlib import Path; from examples.toy_car.__main__ import hold\n"
              "with hold(Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(300)")  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-c", holder, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(SystemExit) as refused:
            main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--methods", "acc_only"])
        message = str(refused.value)
        assert f"another run is writing to {tmp_path}" in message and str(tmp_path / ".lock") in message
        assert "released when that process exits, even if it is killed" in message and "never stale" in message
        assert "need not be deleted" in message
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert (tmp_path / ".lock").exists()  # the file stays ...
    with hold(tmp_path):  # ... but the lock went with the killed process
        pass


def test_two_concurrent_runs_into_one_out_one_refused_nothing_corrupt(tmp_path):
    import os
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "examples.toy_car", "--preset", "tiny", "--out", str(tmp_path), "--no-progress",
           "--methods", "acc_only"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in "ab"]
    outs = [p.communicate(timeout=300) for p in procs]
    codes = sorted(p.returncode for p in procs)
    refused = [err for (_, err), p in zip(outs, procs) if p.returncode != 0]
    assert codes[0] == 0, outs
    assert all("another run" in err and "Traceback" not in err for err in refused), refused
    json.loads((tmp_path / "results.json").read_text())  # complete
    assert not list(tmp_path.rglob("*.tmp"))


# ---------------------------------------------------------------- 10. broken dataset caches
@pytest.mark.parametrize("breakage", ["json list", "not utf-8", "a file instead of the directory"])
def test_a_broken_dataset_cache_is_regenerated(tmp_path, breakage):
    root = tmp_path / "ds"
    expected = load_or_generate(TINY, root, 4, seed=0)["action"].clone()
    if breakage == "json list":
        (root / "dataset.json").write_text("[1, 2, 3]")
    elif breakage == "not utf-8":
        (root / "dataset.json").write_bytes(b"\xff\xfe\x00garbage")
    else:
        shutil.rmtree(root)
        root.write_text("not a directory")
    msgs = []
    again = load_or_generate(TINY, root, 4, seed=0, log=msgs.append)
    assert msgs and "regenerating" in msgs[0] and torch.equal(again["action"], expected)


@pytest.mark.parametrize("item", ["inner=0", "hidden=16,x", "schedule=bogus", "lr=-1", "outer=1.5", "inner_lr_final=2"])
def test_bad_set_values_are_a_cli_error(item):
    from examples.toy_car.__main__ import override

    with pytest.raises(SystemExit, match="--set"):
        override(TINY.train, [item])
