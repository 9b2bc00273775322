"""The paper's figures (environment and rollouts, total-acceleration and control histograms), training curves,
and Table I against the measured rates."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from matplotlib.patches import Circle, Polygon
from tensordict import TensorDict

from .config import Config
from .env import make_track, pedestrian_xy, total_acceleration

LABELS = {"hierarchical": "Hierarchical IALM", "acc_only": "Only total acceleration", "flat": "Both at same level"}


def _draw_track(ax, cfg: Config) -> None:
    track = make_track(cfg.env)
    s = torch.linspace(0, track.length, 400, dtype=torch.float64)
    for lat, style in ((cfg.env.road_half_width, "k-"), (-cfg.env.road_half_width, "k-"), (0.0, "k--"),
                       (cfg.env.lane_offset, "k:")):  # fmt: skip
        x, y = track.point(s, lat)
        ax.plot(x, y, style, lw=0.8 if style != "k:" else 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _car(ax, state: torch.Tensor, cfg: Config, color: str) -> None:
    x, y, psi, _ = state.tolist()
    e = cfg.env
    corners = [(-e.rear_overhang, -e.car_width / 2), (e.wheelbase + e.front_overhang, -e.car_width / 2),
               (e.wheelbase + e.front_overhang, e.car_width / 2), (-e.rear_overhang, e.car_width / 2)]  # fmt: skip
    c, s = math.cos(psi), math.sin(psi)
    pts = [(x + c * u - s * w, y + s * u + c * w) for u, w in corners]
    ax.add_patch(Polygon(pts, closed=True, fc="none", ec=color, lw=0.8))


def environment(expert_ro: TensorDict, learned_ro: TensorDict, demos: TensorDict, cfg: Config, path: Path) -> None:
    """Fig. 1: left, the track, the pedestrian where it appears and an expert rollout; right, the expert cloud."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.5))
    ped = pedestrian_xy(cfg.env, make_track(cfg.env))
    events = expert_ro.get(("next", "appeared"))[:, -1, 0].nonzero().squeeze(-1)
    k = int(events[0]) if events.numel() else 0
    states = expert_ro.get("state")[k]
    for ax in (left, right):
        _draw_track(ax, cfg)
        ax.add_patch(Circle(ped, cfg.env.ped_radius, color="tab:green", alpha=0.7))
    left.plot(states[:, 0], states[:, 1], "r-", lw=0.8)
    for t in range(0, states.shape[0], 10):
        _car(left, states[t], cfg, "tab:red")
    left.set_title("Track, pedestrian (green) and an expert rollout")
    xy = demos.get("state")[:, :2].reshape(-1, round(cfg.demo_time / cfg.env.dt), 2)
    for traj in xy[:200]:
        right.plot(traj[:, 0], traj[:, 1], "-", color="tab:blue", lw=0.3, alpha=0.3)
    learned = learned_ro.get("state")[k]
    right.plot(learned[:, 0], learned[:, 1], "-", color="tab:red", lw=1.5, label="learned (hierarchical)")
    right.legend(loc="center")
    right.set_title("Expert trajectories (blue) and one learned rollout (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def acceleration_histograms(rollouts: dict[str, TensorDict], cfg: Config, path: Path) -> None:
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
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def control_histograms(rollouts: dict[str, TensorDict], path: Path) -> None:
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
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


CURVES = (("penalty", "penalty γ"), ("violation_max", "largest row violation (train)"), ("multiplier_norm", "‖λ‖₂"))
BLOCK_STYLES = {"pedestrian": ("tab:green", "-", "o"), "total_acc": ("tab:purple", "--", "s")}


def training_curves(histories: dict[str, list[dict]], path: Path) -> None:
    """Fig. 4: penalty, largest violation and multiplier norm of every block against outer iterations; one row of
    panels per method, one colour, line style and marker per block, a legend in every panel.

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
            ax.set_xlabel("outer iteration")
            ax.set_ylabel(title)
            ax.set_title(f"{LABELS.get(method, method)}")
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


PAPER = {"expert": 18.0, "hierarchical": 0.0, "acc_only": 31.0, "flat": 14.0}  # Table I of the paper, %


def table_figure(runs: list[dict], path: Path, title: str) -> None:
    """The paper's Table I against the measured collision rates: one group of bars per method, one bar per seed
    with its 95% Wilson interval, the paper's value as a black diamond.

    ``runs`` are results.json dicts (one per seed).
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
        ax.plot(k, PAPER[m], "D", color="k", ms=7, label="paper (Table I)" if k == 0 else None)
    ax.set_xticks(range(len(methods)), [names[m] for m in methods])
    ax.set_ylabel("collision rate [%] (95% interval)")
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
