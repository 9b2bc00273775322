"""The paper's figures: environment and rollouts, total-acceleration histograms, control histograms."""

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
    """Fig. 3: histograms of a and tau, expert vs learned, one row per method."""
    methods = [m for m in LABELS if m in rollouts]
    fig, axes = plt.subplots(len(methods), 2, figsize=(9, 2.8 * len(methods)), squeeze=False)
    expert = rollouts["expert"].get("action").reshape(-1, 2)
    for row, m in zip(axes, methods):
        learned = rollouts[m].get("action").reshape(-1, 2)
        for j, (ax, name) in enumerate(zip(row, ("a [m/s²]", "τ = tan δ"))):
            lo = float(torch.minimum(expert[:, j].min(), learned[:, j].min()))
            hi = float(torch.maximum(expert[:, j].max(), learned[:, j].max()))
            bins = torch.linspace(lo, hi + 1e-6, 60)
            ax.hist(expert[:, j], bins=bins, alpha=0.5, label="expert", color="tab:blue")
            ax.hist(learned[:, j], bins=bins, alpha=0.5, label="learned", color="tab:red")
            ax.set_yscale("log")
            ax.set_xlabel(name)
            ax.set_title(LABELS[m])
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


CURVES = (("penalty", "penalty γ"), ("violation_max", "largest row violation"), ("multiplier_norm", "‖λ‖"))


def training_curves(histories: dict[str, list[dict]], path: Path) -> None:
    """Penalty, largest violation and multiplier norm of every block against outer iterations, per method.

    ``histories`` are the per-outer-iteration ``Report.to_dict()`` rows that ``train`` returns.
    """
    fig, axes = plt.subplots(1, len(CURVES), figsize=(4.2 * len(CURVES), 3.4))
    styles = {"pedestrian": "-", "total_acc": "--"}
    colors = dict(zip(LABELS, ("C0", "C1", "C2")))
    for ax, (field, title) in zip(axes, CURVES):
        for method, rows in histories.items():
            outer = [r["outer_iteration"] for r in rows]
            for key in sorted({k for r in rows for k in r if k.endswith(f"/{field}") and k.count("/") == 2}):
                block = key.split("/")[1]
                values = [max(r[key], 1e-12) for r in rows]
                ax.plot(outer, values, styles.get(block, ":"), color=colors.get(method, "k"),
                        label=f"{LABELS.get(method, method)}: {block}")  # fmt: skip
        ax.set_yscale("log")
        ax.set_xlabel("outer iteration")
        ax.set_title(title)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
