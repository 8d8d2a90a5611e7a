"""Matplotlib (Agg) figures of the evaluation reports: bird's-eye plans, L2 vs horizon, frame strips, bars."""

from __future__ import annotations

from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from doe_ros.world.geometry import box_corners  # noqa: E402

EGO_SIZE = (4.084, 1.85)  # m, the ST-P3 ego box also used by the collision metric
BEV_RANGE = (-10.0, 60.0, 20.0)  # m: behind, ahead, to each side
COLORS = {"model": "tab:green", "expert": "tab:blue", "constant-velocity": "tab:orange", "gt": "tab:blue",
          "copy-last": "tab:gray"}


def draw_bev(ax, plan: np.ndarray | None, gt: np.ndarray | None, agents: Sequence = (), title: str = "",
             gt_valid: np.ndarray | None = None) -> None:
    """One bird's-eye panel in the ego frame: x forward drawn upwards, y left drawn to the left."""
    behind, ahead, side = BEV_RANGE
    for a in agents:
        corners = box_corners(a.x, a.y, a.yaw, a.length, a.width)
        # screen: horizontal = -y (left is left), vertical = x (forward is up)
        ax.add_patch(Polygon(np.column_stack([-corners[:, 1], corners[:, 0]]), closed=True, fc="0.75", ec="0.3",
                             lw=0.6))
        fut = getattr(a, "future", None)
        if fut is not None and np.isfinite(fut).any():
            ax.plot(-fut[:, 1], fut[:, 0], ":", color="0.5", lw=0.7)
    ego = box_corners(0.0, 0.0, 0.0, *EGO_SIZE)
    ax.add_patch(Polygon(np.column_stack([-ego[:, 1], ego[:, 0]]), closed=True, fc="tab:red", ec="k", lw=0.6))
    if gt is not None:
        pts = np.vstack([[0.0, 0.0], gt[:, :2] if gt_valid is None else gt[np.asarray(gt_valid, bool), :2]])
        ax.plot(-pts[:, 1], pts[:, 0], "-o", color=COLORS["gt"], ms=2.5, lw=1.2, label="gt (expert)")
    if plan is not None:
        pts = np.vstack([[0.0, 0.0], plan[:, :2]])
        ax.plot(-pts[:, 1], pts[:, 0], "-o", color=COLORS["model"], ms=2.5, lw=1.2, label="plan")
    ax.set_xlim(-side, side)
    ax.set_ylim(behind, ahead)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)
    ax.grid(alpha=0.3)


def bev_grid_figure(panels: Sequence[dict], cols: int = 4):
    """A grid of bird's-eye panels; each dict holds draw_bev's keyword arguments."""
    rows = max(1, int(np.ceil(len(panels) / cols)))
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax, panel in zip(axes.ravel(), panels):
        draw_bev(ax, **panel)
    if panels:
        axes.ravel()[0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    return fig


def horizon_figure(series: dict[str, dict[str, float | None]], ylabel: str, title: str):
    """Lines of {name: {"1s": v, "2s": v, "3s": v}} against the horizon."""
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for name, values in series.items():
        ks = [k for k in ("1s", "2s", "3s") if values.get(k) is not None]
        if ks:
            ax.plot([int(k[0]) for k in ks], [values[k] for k in ks], "-o", label=name, color=COLORS.get(name))
    ax.set_xticks([1, 2, 3])
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def strip_figure(rows: Sequence[tuple[str, Sequence[np.ndarray | None]]], col_titles: Sequence[str]):
    """Image rows (label, images) under shared column titles; None cells say 'none'."""
    n_cols = max(1, max((len(r[1]) for r in rows), default=1))
    fig, axes = plt.subplots(len(rows), n_cols, figsize=(2.4 * n_cols, 1.6 * len(rows) + 0.4), squeeze=False)
    for r, (label, images) in enumerate(rows):
        for c in range(n_cols):
            ax = axes[r, c]
            img = images[c] if c < len(images) else None
            if img is None:
                ax.text(0.5, 0.5, "none", ha="center", va="center", fontsize=7)
            else:
                ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(label, fontsize=7)
            if r == 0 and c < len(col_titles):
                ax.set_title(col_titles[c], fontsize=7)
    fig.tight_layout()
    return fig


def bars_figure(values: dict[str, dict[str, float | None]], metrics: Sequence[str], title: str):
    """Grouped bars: one group per metric, one bar per policy (None drawn as missing)."""
    fig, ax = plt.subplots(figsize=(1.3 * len(metrics) + 2, 3.4))
    names = list(values)
    width = 0.8 / max(1, len(names))
    for i, name in enumerate(names):
        ys = [values[name].get(m) for m in metrics]
        xs = [j + i * width for j, y in enumerate(ys) if y is not None]
        ax.bar(xs, [y for y in ys if y is not None], width, label=name, color=COLORS.get(name))
    ax.set_xticks([j + width * (len(names) - 1) / 2 for j in range(len(metrics))])
    ax.set_xticklabels(metrics, rotation=30, ha="right", fontsize=7)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def trajectories_figure(tracks: dict[str, Sequence[np.ndarray]], title: str):
    """Odom x/y tracks per policy (each a list of (n, 3) pose arrays, one per episode)."""
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for name, episodes in tracks.items():
        for i, poses in enumerate(episodes):
            if len(poses):
                ax.plot(poses[:, 0], poses[:, 1], "-", color=COLORS.get(name), lw=1, alpha=0.8,
                        label=name if i == 0 else None)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, odom)")
    ax.set_ylabel("y (m, odom)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def divergence_figure(steps: Sequence[int], series: dict[str, Sequence[float | None]], ylabels: dict[str, str],
                      title: str):
    """One panel per series against the imagined step (e.g. PSNR, pose error)."""
    fig, axes = plt.subplots(1, len(series), figsize=(4 * len(series), 3.2), squeeze=False)
    for ax, (name, ys) in zip(axes[0], series.items()):
        pts = [(s, y) for s, y in zip(steps, ys) if y is not None and np.isfinite(y)]
        if pts:
            ax.plot(*zip(*pts), "-o")
        ax.set_xlabel("imagined step (0.5 s each)")
        ax.set_ylabel(ylabels.get(name, name))
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
