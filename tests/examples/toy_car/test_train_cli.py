import dataclasses
import json
import os
import warnings

import pytest
import torch

from examples.toy_car.__main__ import main
from examples.toy_car.config import preset
from examples.toy_car.dataset import load_or_generate
from examples.toy_car.train import METHODS, Data, make_blocks, train, training_seconds

TINY = preset("tiny")


def test_resume_equals_an_uninterrupted_run(tmp_path):
    data = Data.build(load_or_generate(TINY, tmp_path / "ds", TINY.demos, seed=0))
    full, alm_full, _ = train("hierarchical", data, TINY, seed=0, progress=False)
    ckpt = tmp_path / "ckpt.pt"
    short = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, outer=1))
    train("hierarchical", data, short, seed=0, ckpt=ckpt, progress=False)  # "interrupted" after one outer iteration
    assert torch.load(ckpt, weights_only=True)["alm"]["outer_iteration"] == 1
    resumed, alm_res, hist = train("hierarchical", data, TINY, seed=0, ckpt=ckpt, resume=True, progress=False)
    for p, q in zip(full.parameters(), resumed.parameters()):
        assert torch.equal(p, q)
    for name in ("pedestrian", "total_acc"):
        assert torch.equal(alm_full.multipliers(name), alm_res.multipliers(name))
    assert len(hist) == TINY.train.outer
    assert not (tmp_path / "ckpt.pt.tmp").exists()
    # the training time adds up over the sittings: the first iteration's from the checkpoint, the rest from here
    first = torch.load(ckpt, weights_only=True)["history"][0]["seconds"]
    assert hist[0]["seconds"] == first and all(h["seconds"] > 0 for h in hist)
    assert training_seconds(hist) == sum(h["seconds"] for h in hist)
    assert training_seconds([{"seconds": 1.0}, {}]) is None  # an older checkpoint's iterations: not known


def test_blocks_per_method(tmp_path):
    data = Data.build(load_or_generate(TINY, tmp_path / "ds", TINY.demos, seed=0))
    n_a, n_b = data.n, data.ped_rows.numel()
    hier = {b.name: b for b in make_blocks("hierarchical", data, TINY)}
    assert hier["pedestrian"].priority < hier["total_acc"].priority
    assert [b.name for b in make_blocks("acc_only", data, TINY)] == ["total_acc"]
    flat = {b.name: b for b in make_blocks("flat", data, TINY)}
    assert flat["pedestrian"].priority == flat["total_acc"].priority
    # per-row normalization: under "mean" a row weighs penalty / rows, equal for both blocks
    assert abs(flat["pedestrian"].penalty(0) / n_b - flat["total_acc"].penalty(0) / n_a) < 1e-12
    lex = {b.name: b for b in make_blocks("lexalm", data, TINY)}  # the hierarchical method's blocks, nothing set
    assert {n: (b.priority, b.shape, b.penalty) for n, b in lex.items()} == {
        n: (b.priority, b.shape, None) for n, b in hier.items()
    }
    assert set(METHODS) == {"hierarchical", "acc_only", "flat", "lexalm"}


def test_cli_end_to_end_tiny(tmp_path, capsys, monkeypatch):
    from examples.toy_car import figures

    captions = []
    caption = figures._caption
    monkeypatch.setattr(figures, "_caption", lambda fig, text: captions.append(text) or caption(fig, text))
    results = main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress"])
    assert captions == ["preset tiny, seed 0, fp32"] * 4  # fig1-fig4 say the run they show
    out = capsys.readouterr().out
    assert "| Collision Rate (%) |" in out and "Hierarchical IALM" in out
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["preset"] == "tiny" and saved["rollouts"] == TINY.rollouts
    for m in ("expert", "hierarchical", "acc_only", "flat", "lexalm"):
        r = saved["methods"][m]
        assert 0 <= r["collision_rate"] <= 1 and r["collision_ci95"][0] <= r["collision_rate"] <= r["collision_ci95"][1]
        for key in ("collision_rate_event", "events", "acc_violation_step_share", "acc_excess_mean",
                    "acc_excess_max", "offroad_rate"):  # fmt: skip
            assert key in r
    assert "bc_mse" in saved["methods"]["hierarchical"] and "report" in saved["methods"]["flat"]
    for fig in ("fig1_environment.png", "fig2_total_acceleration.png", "fig3_controls.png",
                "fig4_training_curves.png"):  # fmt: skip
        assert (tmp_path / fig).stat().st_size > 10_000
    assert results["methods"].keys() == saved["methods"].keys()
    # the loggers' view: one CSV row per method and outer iteration, the report's flat scalars
    import csv

    rows = list(csv.DictReader((tmp_path / "training_history.csv").open()))
    assert len(rows) == 4 * TINY.train.outer and {r["method"] for r in rows} == set(METHODS)
    hier = [r for r in rows if r["method"] == "hierarchical"]
    assert [float(r["outer_iteration"]) for r in hier] == [float(i) for i in range(1, TINY.train.outer + 1)]
    assert float(hier[-1]["level1/total_acc/penalty"]) == saved["methods"]["hierarchical"]["report"][
        "level1/total_acc/penalty"]  # fmt: skip
    # a second run with --resume reuses the dataset cache and the finished checkpoints
    again = main(["--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--resume"])
    assert again["methods"]["hierarchical"]["collision_rate"] == saved["methods"]["hierarchical"]["collision_rate"]
    for m in ("hierarchical", "acc_only", "flat"):  # nothing left to train: the first run's time, not this one's 0
        assert again["methods"][m]["train_seconds"] == saved["methods"][m]["train_seconds"] > 0


def test_the_flat_penalties_are_described_as_the_code_sets_them(tmp_path):
    """The flat method's pedestrian penalty is 15·n_B/n_A ("per_row"), not 15: the log line before its training says
    so with the numbers its report shows."""
    from examples.toy_car.__main__ import flat_penalties

    data = Data.build(load_or_generate(TINY, tmp_path / "ds", TINY.demos, seed=0))
    n_a, n_b = data.n, data.ped_rows.numel()
    gamma_b = {b.name: b for b in make_blocks("flat", data, TINY)}["pedestrian"].penalty(0)
    assert gamma_b == pytest.approx(15 * n_b / n_a)
    line = flat_penalties(data, TINY)
    assert f"pedestrian γ = 15·n_B/n_A = 15·{n_b}/{n_a} = {gamma_b:.4g}" in line and "total_acc γ = 15" in line
    per_block = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, flat_normalization="per_block"))
    assert "pedestrian γ = 15 (flat_normalization=per_block" in flat_penalties(data, per_block)


def run_cli(out, *flags: str):
    """``python -m examples.toy_car`` (tiny preset, one method) as a subprocess, its stderr a pipe (not a terminal)."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "examples.toy_car", "--preset", "tiny", "--out", str(out), "--methods", "acc_only",
           "--threads", "1", *flags]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, timeout=300, env=env)  # bytes: text mode would turn \r into \n
    return done.returncode, done.stderr.decode()


def test_progress_is_a_line_log_off_a_terminal_unless_a_bar_is_asked_for(tmp_path):
    """As tqdm users expect: a log file gets one line per outer iteration, no carriage-return frames; ``--progress``
    forces the bar, ``--no-progress`` the lines, and the two together are refused."""
    code, err = run_cli(tmp_path)
    assert code == 0, err[-3000:]
    assert "\r" not in err
    assert [line.split(",")[0] for line in err.split("\n") if ": outer " in line] == [
        f"acc_only: outer {i}/{TINY.train.outer}" for i in range(1, TINY.train.outer + 1)
    ]
    code, err = run_cli(tmp_path, "--progress")
    assert code == 0, err[-3000:]
    assert "\racc_only:" in err and ": outer " not in err  # tqdm's frames
    code, err = run_cli(tmp_path, "--progress", "--no-progress")
    assert code == 2 and "not allowed with argument" in err


def test_summarize_reads_results(tmp_path, capsys):
    from examples.toy_car.summarize import main as summarize

    run = {"seed": 3, "seconds": 12.0, "methods": {}}
    for m, rate in (("expert", 0.18), ("hierarchical", 0.0), ("acc_only", 0.3), ("flat", 0.1)):
        run["methods"][m] = {"collision_rate": rate, "collision_rate_event": rate * 2, "events": 600,
                             "acc_violation_step_share": 0.01, "acc_excess_mean": 0.1, "acc_excess_max": 0.2,
                             "offroad_rate": 0.0}  # fmt: skip
    for m in run["methods"]:
        run["methods"][m]["collision_ci95"] = [0.0, 0.5]
    (tmp_path / "r.json").write_text(json.dumps(run))
    summarize([str(tmp_path / "r.json"), "--figure", str(tmp_path / "table.png")])
    out = capsys.readouterr().out
    assert "| 3 | 18.0% | 0.0% | 30.0% | 10.0% | yes |" in out
    assert "| flat | 10.0%, seed 3: 10.0% | 0.0%, seed 3: 0.0% |" in out  # the worst seed per method
    assert (tmp_path / "table.png").stat().st_size > 10_000


def test_summarize_merges_only_consistent_runs_of_a_seed(tmp_path, capsys):
    import pytest

    from examples.toy_car.summarize import main as summarize

    def figures(rate, events=600):
        return {"collision_rate": rate, "collision_ci95": [0.0, 0.5], "collision_rate_event": rate * 2,
                "events": events, "acc_violation_step_share": 0.01, "acc_excess_mean": 0.1, "acc_excess_max": 0.2,
                "offroad_rate": 0.0}  # fmt: skip

    def run(method, rate, precision, seconds, **kw):  # one method per run, as --methods makes; each has the expert
        return {"seed": 1, "seconds": seconds, "preset": "paper", "rollouts": 2000, "event_probability": 0.3,
                "trigger_distance": 1.15, "train": {"precision": precision},
                "methods": {"expert": figures(0.17), method: figures(rate)}, **kw}  # fmt: skip

    paths = []
    runs = (
        run("hierarchical", 0.0, "bf16", 100.0),
        run("acc_only", 0.19, "fp32", 200.0),
        run("flat", 0.11, "fp32", 300.0),
    )
    runs[0]["methods"]["hierarchical"]["train_seconds"] = 40.0  # the others' from checkpoints without the times
    for k, r in enumerate(runs):
        paths.append(tmp_path / f"{k}.json")
        paths[-1].write_text(json.dumps(r))
    summarize([str(p) for p in paths])
    out = capsys.readouterr().out
    assert "| 1 | 17.0% | 0.0% | 19.0% | 11.0% | yes |" in out  # one row of Table I from the three runs
    assert "| 1 | hierarchical (bf16) |" in out and "| 1 | acc_only (fp32) |" in out and "| 1 | expert |" in out
    assert "600 s" in out  # the seed's runs' wall times together
    assert "seed 1 training: hierarchical 40 s, acc_only unknown, flat unknown" in out
    bad = tmp_path / "bad.json"
    other_expert = run("flat", 0.11, "fp32", 1.0)
    other_expert["methods"]["expert"]["events"] = 599
    other_calibration = run("flat", 0.11, "fp32", 1.0, event_probability=0.45)
    for wrong, message in ((other_expert, "expert with different events"),
                           (other_calibration, "differ in event_probability")):  # fmt: skip
        bad.write_text(json.dumps(wrong))
        with pytest.raises(ValueError, match=f"seed 1: two runs .*{message}"):
            summarize([str(paths[0]), str(bad)])


def test_each_training_option_name_selects_its_setting(tmp_path):
    import pytest

    from examples.toy_car.train import HIERARCHICAL_SCHEDULES, SCHEDULES

    data = Data.build(load_or_generate(TINY, tmp_path / "ds", TINY.demos, seed=0))
    strat = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, ped_sampling="stratified"))
    _, alm, hist = train("hierarchical", data, strat, seed=0, progress=False)
    assert alm.outer_iteration == TINY.train.outer and len(hist) == TINY.train.outer
    for name in SCHEDULES:
        cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, schedule=name))
        blocks = {b.name: b for b in make_blocks("hierarchical", data, cfg)}
        if name in ("staged", "default"):  # StagedALM's one constant penalty; lexalm's defaults
            assert blocks["pedestrian"].penalty is None and blocks["total_acc"].penalty is None
            continue
        gamma_b, gamma_a = HIERARCHICAL_SCHEDULES[name]
        assert blocks["pedestrian"].penalty(3) == gamma_b(3) and blocks["total_acc"].penalty(3) == gamma_a(3)
    from examples.toy_car.train import STAGED
    from lexalm import StagedALM

    staged = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, schedule="staged", outer=4))
    _, alm, hist = train("hierarchical", data, staged, seed=0, progress=False)
    first = STAGED["max_stage_iterations"][0]  # B's stage ends by count (A's may settle early on tiny data)
    assert isinstance(alm, StagedALM) and alm.stage_ends[0] == first
    assert alm.penalty("total_acc") == STAGED["penalty"] and len(hist) == 4
    for field in ("schedule", "ped_sampling", "flat_normalization"):  # a typo is an error, never another setting
        with pytest.raises(ValueError, match=f"{field} must be one of"):
            dataclasses.replace(TINY.train, **{field: "x"})


def test_set_overrides_parse_as_the_field_types():
    import pytest

    from examples.toy_car.__main__ import override

    tc = override(TINY.train, ["inner=7", "lr=0.5", "hidden=8,4", "ped_sampling=stratified"])
    assert (tc.inner, tc.lr, tc.hidden, tc.ped_sampling) == (7, 0.5, (8, 4), "stratified")
    with pytest.raises(SystemExit, match="FIELD=VALUE"):
        override(TINY.train, ["nope=1"])


def test_torchrun_two_ranks_on_cpu(tmp_path):
    """``torchrun --nproc_per_node 2 -m examples.toy_car``: both ranks train their shards, rank 0 evaluates."""
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "examples.toy_car",
           "--preset", "tiny", "--out", str(tmp_path), "--no-progress", "--methods", "hierarchical"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["world_size"] == 2 and "hierarchical" in results["methods"]
    assert "Hierarchical IALM" in done.stdout


def test_schedule_names_are_the_configs_choices():
    import typing

    from examples.toy_car.config import Schedule
    from examples.toy_car.train import SCHEDULES

    assert set(typing.get_args(Schedule)) == set(SCHEDULES)


def test_the_inner_learning_rate_is_a_cosine_restarted_every_outer_iteration(tmp_path):
    """The lr schedule drives the wrapper: at inner step k of every outer iteration, lr * (f + (1 - f) cos-bump)."""
    import math

    data = Data.build(load_or_generate(TINY, tmp_path / "ds", TINY.demos, seed=0))
    from examples.toy_car.train import start

    run = start("hierarchical", data, TINY, seed=0, world=1)
    tc, seen = TINY.train, []
    for _ in range(2 * tc.inner):
        seen.append(run.alm.param_groups[0]["lr"])
        run.alm.step()
        run.lr_schedule.step()
    f = tc.inner_lr_final
    want = [tc.lr * (f + (1 - f) * 0.5 * (1 + math.cos(math.pi * k / tc.inner))) for k in range(tc.inner)] * 2
    assert seen == pytest.approx(want, rel=1e-12)


def test_bf16_on_a_cpu_without_native_bfloat16_is_named(monkeypatch):
    """On a CPU without AVX512-BF16 or AMX, bfloat16 matrix products are emulated (the 4x512 step 21.8x slower than
    fp32 on an AVX2-only AMD EPYC, benchmarks/README.md): the run says so instead of crawling in silence."""
    from examples.toy_car.train import slow_bf16

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    why = slow_bf16("cpu")
    assert why is not None and "without AVX512-BF16 or AMX" in why and "--precision fp32" in why
    assert slow_bf16("cuda") is None
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert slow_bf16("cpu") is None


def test_the_cli_warns_before_a_bf16_run_on_such_a_cpu(monkeypatch, tmp_path):
    """The warning reaches the command line (the run itself replaced: only the check before it is under test)."""
    from examples.toy_car import __main__ as cli

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(cli, "run", lambda *args: {})
    with pytest.warns(RuntimeWarning, match="without AVX512-BF16 or AMX"):
        cli.main(["--preset", "tiny", "--precision", "bf16", "--out", str(tmp_path)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cli.main(["--preset", "tiny", "--out", str(tmp_path)])  # fp32: no warning


def test_the_ladder_setting_reaches_lexalm_s_inexact_regime(tmp_path):
    """``--set ladder=growth=1``: lexalm's default runs ``Ladder(growth=1)``, so after 2 outer iterations the top
    level's penalty is (1 + 2)^1 = 3 times the fixed ladder's and the lowest's the same (by hand); a setting Ladder
    refuses is an error naming it, never another setting."""
    from examples.toy_car.__main__ import override

    data = Data.build(load_or_generate(TINY, tmp_path / "ds", TINY.demos, seed=0))
    grown = dataclasses.replace(TINY, train=override(TINY.train, ["ladder=growth=1"]))
    _, fixed, _ = train("lexalm", data, TINY, seed=0, progress=False)
    _, alm, _ = train("lexalm", data, grown, seed=0, progress=False)
    assert alm.outer_iteration == fixed.outer_iteration == 2
    assert alm.penalty("pedestrian") == pytest.approx(3 * fixed.penalty("pedestrian"), rel=1e-12)
    assert alm.penalty("total_acc") == pytest.approx(fixed.penalty("total_acc"), rel=1e-12)
    for bad, named in (("grwth=1", "grwth"), ("growth", "KEY=VALUE"), ("hold=0", "hold")):
        with pytest.raises(SystemExit, match=named):
            override(TINY.train, [f"ladder={bad}"])
    with pytest.raises(SystemExit, match="does not run"):  # a setting of no method run: refused, not recorded
        main(["--preset", "tiny", "--methods", "hierarchical", "--set", "ladder=growth=1", "--out", str(tmp_path)])


def test_a_ladder_setting_of_true_or_false_is_a_bool():
    """``--set ladder=restart=false``: Ladder's flag as a bool (any case), numbers as before; a word that is neither
    is refused, as Ladder would refuse a number for the flag."""
    from examples.toy_car.config import ladder_settings

    assert ladder_settings("restart=false,growth=1") == {"restart": False, "growth": 1}
    assert ladder_settings("restart=True") == {"restart": True}
    for bad in ("restart=maybe", "restart=0"):
        with pytest.raises(ValueError, match="ladder"):
            ladder_settings(bad)
