"""Pictures people would rather look at: towers, and towers coloured by risk.

matplotlib with the Agg backend (no display needed), imported only when a
picture is drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from . import geometry
from .tower import Tower


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def block_outlines_xz(tower: Tower) -> list[np.ndarray]:
    """Side view (x, z): each block's rotated box projected onto the x-z plane."""
    out = []
    for b in tower.blocks:
        r = geometry.quat_to_matrix(np.array(b.orientation_xyzw))
        half = 0.5 * np.array(b.size_m)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        world = corners @ r.T + np.array(b.position_m)
        hull = geometry.convex_hull(world[:, [0, 2]])
        out.append(hull)
    return out


def block_outlines_xy(tower: Tower) -> list[np.ndarray]:
    axes = geometry.footprint_axes(tower.sizes, tower.poses[:, 3:7])
    return list(geometry.footprint_corners(tower.poses[:, :2], axes))


def draw_tower(
    ax_side: Any,
    ax_top: Any | None,
    tower: Tower,
    colours: Sequence[Any] | None = None,
    labels: Sequence[str] | None = None,
    highlight: int | None = None,
) -> None:
    plt = _pyplot()
    cmap = plt.get_cmap("tab10")
    colours = colours or [cmap(i % 10) for i in range(tower.n_blocks)]
    for i, poly in enumerate(block_outlines_xz(tower)):
        ax_side.fill(poly[:, 0] * 100, poly[:, 1] * 100, facecolor=colours[i], edgecolor="black",
                     linewidth=2.0 if i == highlight else 0.8, alpha=0.9)
        if labels:
            c = poly.mean(axis=0) * 100
            ax_side.text(c[0], c[1], labels[i], ha="center", va="center", fontsize=7)
    ax_side.axhline(0, color="saddlebrown", linewidth=3)
    ax_side.set_aspect("equal")
    ax_side.set_xlabel("x (cm)")
    ax_side.set_ylabel("z (cm)")
    ax_side.set_title("side view")
    if ax_top is not None:
        for i, poly in enumerate(block_outlines_xy(tower)):
            closed = np.vstack([poly, poly[:1]]) * 100
            ax_top.fill(closed[:, 0], closed[:, 1], facecolor=colours[i], edgecolor="black",
                        alpha=0.35 + 0.6 * (i + 1) / tower.n_blocks, linewidth=0.8)
        ax_top.set_aspect("equal")
        ax_top.set_xlabel("x (cm)")
        ax_top.set_ylabel("y (cm)")
        ax_top.set_title("top view")


def explanation_picture(episode: dict[str, Any], answer: dict[str, Any], path: str | Path) -> Path:
    """PN/PS/PNS bars per cause with 95% intervals; the factual beside the counterfactual final tower of the top cause."""
    from .tower import Tower, parse_block, parse_tower

    plt = _pyplot()
    causes = answer["causes"]
    picture = answer.get("picture")
    fig = plt.figure(figsize=(13, 4.8))
    grid = fig.add_gridspec(1, 3, width_ratios=[1.6, 1, 1])
    ax = fig.add_subplot(grid[0, 0])
    width = 0.26
    colours = {"pn": "tab:blue", "ps": "tab:orange", "pns": "tab:green"}
    for k, name in enumerate(("pn", "ps", "pns")):
        xs, ys, lo, hi = [], [], [], []
        for i, c in enumerate(causes):
            est = c[name]
            if est["value"] is None:
                continue
            xs.append(i + (k - 1) * width)
            ys.append(est["value"])
            lo.append(max(0.0, est["value"] - est["ci"][0]))
            hi.append(max(0.0, est["ci"][1] - est["value"]))
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=3, color=colours[name], label=name.upper())
    ax.set_xticks(range(len(causes)))
    ax.set_xticklabels([c["variable"] for c in causes], rotation=20, ha="right", fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("probability (95% interval)")
    ax.set_title(f"causes, ranked by PNS ({answer['accepted']} consistent samples)", fontsize=10)
    ax.legend(fontsize=8)
    if picture is not None:
        base = parse_tower(episode["tower"])
        placed = parse_block(episode["block"], field="block", require_position=False)
        blocks = base.blocks + (placed,)
        for col, world in enumerate(("factual", "counterfactual")):
            axw = fig.add_subplot(grid[0, 1 + col])
            w = picture[world]
            tower = Tower(tuple(b.with_pose(np.array(p)) for b, p in zip(blocks, w["final"])))
            draw_tower(axw, None, tower, labels=[b.name for b in blocks], highlight=len(blocks) - 1)
            start = Tower(tuple(b.with_pose(np.array(p)) for b, p in zip(blocks, w["initial"])))
            for poly in block_outlines_xz(start):
                closed = np.vstack([poly, poly[:1]]) * 100
                axw.plot(closed[:, 0], closed[:, 1], color="grey", linestyle="--", linewidth=0.7)
            what = "factual" if world == "factual" else f"{picture['variable']} at nominal"
            axw.set_title(f"{what}: {'fell' if w['fell'] else 'stood'} (sample {picture['sample']})", fontsize=10)
    summary = answer.get("summary", "")
    fig.suptitle("\n".join(_wrap(summary, 150)[:3]), fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.88))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width)


def stability_picture(tower: Tower, answer: dict[str, Any], path: str | Path, title: str | None = None) -> Path:
    """Side and top view with each block coloured by its probability of falling."""
    plt = _pyplot()
    fig, (ax_side, ax_top) = plt.subplots(1, 2, figsize=(9, 4.5))
    p_fell = [b["p_fell"] for b in answer["blocks"]]
    cmap = plt.get_cmap("RdYlGn_r")
    colours = [cmap(p) for p in p_fell]
    labels = [f"{b.name}\n{p:.2f}" for b, p in zip(tower.blocks, p_fell)]
    draw_tower(ax_side, ax_top, tower, colours, labels)
    lo, hi = answer["ci"]
    fig.suptitle(title or f"P(stands) = {answer['p_stable']:.3f}  [{lo:.3f}, {hi:.3f}]  "
                 f"({answer['samples']} samples, {answer['backend']})")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    fig.colorbar(sm, ax=[ax_side, ax_top], label="P(block falls)", shrink=0.8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
