"""The paper's figures (environment and rollouts, total-acceleration and control histograms), training curves,
and Table I against the measured rates.

Every figure function takes a ``caption`` (the run's preset and seed, :func:`run_caption`; Table I's from its runs,
:func:`runs_caption`), written small above the panels, and returns the (closed) figure it saved.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon
from matplotlib.ticker import MaxNLocator
from tensordict import TensorDict

from .config import Config
from .env import make_track, pedestrian_xy, total_acceleration

LABELS = {
    "hierarchical": "Hierarchical IALM",
    "acc_only": "Only total acceleration",
    "flat": "Both at same level",
    "lexalm": "lexalm defaults",
}
TRAVEL = "direction of travel (counter-clockwise)"


def run_caption(preset: str, seed: int, precision: str = "fp32", overrides: list[str] | tuple[str, ...] = ()) -> str:
    """The caption of one run's figures: ``"preset quick, seed 0, fp32"``, and its ``--set`` overrides if any."""
    return ", ".join([f"preset {preset}", f"seed {seed}", precision, *(f"--set {o}" for o in overrides)])


def runs_caption(runs: list[dict]) -> str:
    """The caption of a figure over several runs (results.json dicts): their presets, seeds and precisions."""
    presets = sorted({str(r["preset"]) for r in runs if "preset" in r}) or ["not recorded"]
    seeds = sorted({int(r["seed"]) for r in runs})
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1)):
        seed_text = f"seeds {seeds[0]}–{seeds[-1]}"
    else:
        seed_text = ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))
    precisions: set[str] = set()
    for r in runs:  # a merged run maps each method to its precision (summarize.merge), a single run has train's
        by_method = r.get("precision")
        found = by_method.values() if isinstance(by_method, dict) else [r.get("train", {}).get("precision")]
        precisions |= {p for p in found if p}
    return ", ".join(["preset " + " and ".join(presets), seed_text, *sorted(precisions)])


def _caption(fig: Figure, caption: str | None) -> None:
    """Write ``caption`` small above the figure's panels (nothing for ``None``)."""
    if caption:
        fig.suptitle(caption, fontsize=8, color="0.3", x=0.99, ha="right")


def _draw_track(ax, cfg: Config) -> Line2D:
    """The road's edges, centerline (dashed) and outer lane (dotted), and an arrow on the centerline of each straight
    in the direction of travel (increasing progress: counter-clockwise). Returns a legend handle for the arrows."""
    track = make_track(cfg.env)
    s = torch.linspace(0, track.length, 400, dtype=torch.float64)
    for lat, style in ((cfg.env.road_half_width, "k-"), (-cfg.env.road_half_width, "k-"), (0.0, "k--"),
                       (cfg.env.lane_offset, "k:")):  # fmt: skip
        x, y = track.point(s, lat)
        ax.plot(x, y, style, lw=0.8 if style != "k:" else 0.5)
    half = min(0.8, track.straight / 4)  # half an arrow's length [m]
    for middle in (track.straight / 2, 1.5 * track.straight + track.arc):  # the bottom straight (east), the top (west)
        x, y = track.point(torch.tensor([middle - half, middle + half], dtype=torch.float64), 0.0)
        ax.annotate("", xy=(float(x[1]), float(y[1])), xytext=(float(x[0]), float(y[0])),
                    arrowprops={"arrowstyle": "-|>", "color": "k", "lw": 1.5, "mutation_scale": 16})  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return Line2D([], [], color="k", ls="none", marker=r"$\rightarrow$", ms=14, label=TRAVEL)


def _car(ax, state: torch.Tensor, cfg: Config, color: str) -> None:
    x, y, psi, _ = state.tolist()
    e = cfg.env
    corners = [(-e.rear_overhang, -e.car_width / 2), (e.wheelbase + e.front_overhang, -e.car_width / 2),
               (e.wheelbase + e.front_overhang, e.car_width / 2), (-e.rear_overhang, e.car_width / 2)]  # fmt: skip
    c, s = math.cos(psi), math.sin(psi)
    pts = [(x + c * u - s * w, y + s * u + c * w) for u, w in corners]
    ax.add_patch(Polygon(pts, closed=True, fc="none", ec=color, lw=0.8))


def environment(
    expert_ro: TensorDict,
    learned_ro: TensorDict,
    demos: TensorDict,
    cfg: Config,
    path: Path,
    caption: str | None = None,
) -> Figure:
    """Fig. 1: left, the track, the pedestrian where it appears and an expert rollout; right, the expert cloud."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    ped = pedestrian_xy(cfg.env, make_track(cfg.env))
    events = expert_ro.get(("next", "appeared"))[:, -1, 0].nonzero().squeeze(-1)
    k = int(events[0]) if events.numel() else 0
    states = expert_ro.get("state")[k]
    for ax in (left, right):
        travel = _draw_track(ax, cfg)
        pedestrian = ax.add_patch(Circle(ped, cfg.env.ped_radius, color="tab:green", alpha=0.7, label="pedestrian"))
    every = 10  # steps between the car's outlines
    what = "expert rollout with a pedestrian event" if events.numel() else "expert rollout"
    (expert_line,) = left.plot(states[:, 0], states[:, 1], "r-", lw=0.8,
                               label=f"{what} (the car every {every * cfg.env.dt:g} s)")  # fmt: skip
    for t in range(0, states.shape[0], every):
        _car(left, states[t], cfg, "tab:red")
    left.legend(handles=[expert_line, pedestrian, travel], loc="center", fontsize=8)
    left.set_title("Track, pedestrian (green) and an expert rollout")
    xy = demos.get("state")[:, :2].reshape(-1, round(cfg.demo_time / cfg.env.dt), 2)
    shown = xy[:200]
    for traj in shown:
        right.plot(traj[:, 0], traj[:, 1], "-", color="tab:blue", lw=0.3, alpha=0.3)
    bundle = Line2D([], [], color="tab:blue", lw=1.2, alpha=0.6,
                    label=f"expert demonstrations ({len(shown)} of {len(xy)})")  # fmt: skip
    learned = learned_ro.get("state")[k]
    (learned_line,) = right.plot(learned[:, 0], learned[:, 1], "-", color="tab:red", lw=1.5,
                                 label="learned (hierarchical)")  # fmt: skip
    right.legend(handles=[bundle, learned_line, pedestrian, travel], loc="center", fontsize=8)
    right.set_title("Expert trajectories (blue) and one learned rollout (red)")
    return _save(fig, path, 120, caption)


def _save(fig: Figure, path: Path, dpi: int, caption: str | None) -> Figure:
    _caption(fig, caption)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return fig


def acceleration_histograms(
    rollouts: dict[str, TensorDict], cfg: Config, path: Path, caption: str | None = None
) -> Figure:
    """Fig. 2: total acceleration, learned vs expert, one panel per method, log y, the limit marked."""
    methods = [m for m in LABELS if m in rollouts]
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 3.4), sharey=True, squeeze=False)
    acc = {m: total_acceleration(ro.get("action"), ro.get("state"), cfg.env.wheelbase).flatten()
           for m, ro in rollouts.items()}  # fmt: skip
    bins = torch.linspace(0, max(float(a.max()) for a in acc.values()) + 0.1, 60)
    for ax, m in zip(axes[0], methods):
        ax.hist(acc["expert"], bins=bins, alpha=0.5, label="expert", color="tab:blue")
        ax.hist(acc[m], bins=bins, alpha=0.5, label="learned", color="tab:red")
        ax.axvline(cfg.constraints.a_max, color="k", ls="--", lw=1, label="limit 2.5")
        ax.set_yscale("log")
        ax.set_title(LABELS[m])
        ax.set_xlabel("total acceleration [m/s²]")
    axes[0][0].set_ylabel("steps")
    axes[0][0].legend()
    return _save(fig, path, 120, caption)


def control_histograms(rollouts: dict[str, TensorDict], path: Path, caption: str | None = None) -> Figure:
    """Fig. 3: histograms of a and tau, expert vs learned, one row per method, every panel labelled."""
    methods = [m for m in LABELS if m in rollouts]
    fig, axes = plt.subplots(len(methods), 2, figsize=(10, 2.9 * len(methods)), squeeze=False)
    expert = rollouts["expert"].get("action").reshape(-1, 2)
    for row, m in zip(axes, methods):
        learned = rollouts[m].get("action").reshape(-1, 2)
        for j, (ax, name) in enumerate(zip(row, ("longitudinal acceleration a [m/s²]", "steering τ = tan δ"))):
            lo = float(torch.minimum(expert[:, j].min(), learned[:, j].min()))
            hi = float(torch.maximum(expert[:, j].max(), learned[:, j].max()))
            bins = torch.linspace(lo, hi + 1e-6, 60)
            ax.hist(expert[:, j], bins=bins, alpha=0.5, label="expert", color="tab:blue")
            ax.hist(learned[:, j], bins=bins, alpha=0.5, label=LABELS[m], color="tab:red")
            ax.set_yscale("log")
            ax.set_xlabel(name)
            ax.set_ylabel("steps (log)")
            ax.set_title(f"{LABELS[m]}: {'a' if j == 0 else 'τ'}")
            ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path, 120, caption)


CURVES = (("penalty", "penalty γ"), ("violation_max", "largest row violation (train)"), ("multiplier_norm", "‖λ‖₂"))
BLOCK_STYLES = {"pedestrian": ("tab:green", "-", "o"), "total_acc": ("tab:purple", "--", "s")}


def training_curves(histories: dict[str, list[dict]], path: Path, caption: str | None = None) -> Figure:
    """Fig. 4: penalty, largest violation and multiplier norm of every block against outer iterations (integer
    ticks); one row of panels per method, one colour, line style and marker per block, a legend in every panel.

    ``histories`` are the per-outer-iteration ``Report.to_dict()`` rows that ``train`` returns.
    """
    methods = list(histories)
    fig, axes = plt.subplots(len(methods), len(CURVES), figsize=(4.3 * len(CURVES), 2.9 * len(methods)),
                             squeeze=False)  # fmt: skip
    for row, method in zip(axes, methods):
        rows = histories[method]
        outer = [r["outer_iteration"] for r in rows]
        for ax, (field, title) in zip(row, CURVES):
            for key in sorted({k for r in rows for k in r if k.endswith(f"/{field}") and k.count("/") == 2}):
                block = key.split("/")[1]
                color, style, marker = BLOCK_STYLES.get(block, ("k", ":", "x"))
                values = [max(r[key], 1e-12) for r in rows]
                ax.plot(outer, values, style, color=color, marker=marker, ms=3, label=block)
            ax.set_yscale("log")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlabel("outer iteration")
            ax.set_ylabel(title)
            ax.set_title(f"{LABELS.get(method, method)}")
            ax.legend(fontsize=8)
    return _save(fig, path, 110, caption)


PAPER = {"expert": 18.0, "hierarchical": 0.0, "acc_only": 31.0, "flat": 14.0}  # Table I of the paper, %


def table_figure(runs: list[dict], path: Path, title: str, caption: str | None = None) -> Figure:
    """The paper's Table I against the measured collision rates: one group of bars per method, one bar per seed
    with its 95% Wilson interval, the paper's value as a black diamond.

    ``runs`` are results.json dicts (one per seed); ``caption`` defaults to their presets, seeds and precisions
    (:func:`runs_caption`).
    """
    methods = [m for m in ("expert", *LABELS) if all(m in r["methods"] for r in runs)]
    names = {"expert": "Expert", **LABELS}
    fig, ax = plt.subplots(figsize=(1.9 * len(methods) + 2.5, 3.8))
    width = 0.8 / max(len(runs), 1)
    for k, m in enumerate(methods):
        for j, r in enumerate(runs):
            rate = 100 * r["methods"][m]["collision_rate"]
            lo, hi = (100 * v for v in r["methods"][m]["collision_ci95"])
            x = k - 0.4 + width * (j + 0.5)
            ax.bar(x, rate, width * 0.9, color=f"C{j % 10}", label=f"seed {r['seed']}" if k == 0 else None)
            ax.errorbar(x, rate, yerr=[[max(rate - lo, 0.0)], [max(hi - rate, 0.0)]], color="k", lw=0.8, capsize=2)
        if m in PAPER:  # lexalm's defaults are not in the paper
            ax.plot(k, PAPER[m], "D", color="k", ms=7, label="paper (Table I)" if k == 0 else None)
    ax.set_xticks(range(len(methods)), [names[m] for m in methods])
    ax.set_ylabel("collision rate [%] (95% interval)")
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=2)
    return _save(fig, path, 120, runs_caption(runs) if caption is None else caption)
