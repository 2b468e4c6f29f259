"""Pictures people would rather look at: towers, and towers coloured by risk.

matplotlib with the Agg backend (no display needed), imported only when a
picture is drawn (the CLI prints its answer first). A block named after a
colour ("red", "lightblue", "green_2") is drawn in that colour; when any block's
name is not a colour, a legend names the blocks. Every picture is saved with a
tight bounding box, so no legend or label is cut off.
"""

from __future__ import annotations

import re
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


def name_colour(name: str) -> str | None:
    """The CSS colour a block's name gives ("red", "Light Blue", "green_2", "block-yellow"), or None."""
    from matplotlib import colors

    words = [w for w in re.split(r"[^a-z]+", name.lower()) if w]
    for candidate in ("".join(words), *words):
        if len(candidate) > 1 and candidate in colors.CSS4_COLORS:
            return candidate
    return None


def block_colours(names: Sequence[str]) -> tuple[list[Any], bool]:
    """A colour per block: its name's colour, else one of a palette not used by a name.

    The second value says whether every colour came from a name (no legend needed)."""
    plt = _pyplot()
    from matplotlib import colors

    named = [name_colour(n) for n in names]
    taken = {colors.to_hex(c) for c in named if c is not None}
    palette = [c for c in (plt.get_cmap("tab10")(i) for i in range(10)) if colors.to_hex(c) not in taken]
    out: list[Any] = []
    k = 0
    for c in named:
        if c is None:
            c = palette[k % len(palette)]
            k += 1
        out.append(c)
    return out, all(c is not None for c in named)


def _text_colour(colour: Any) -> str:
    from matplotlib import colors

    r, g, b = colors.to_rgb(colour)
    return "white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.45 else "black"


def _tidy_side_axes(ax: Any, outlines: list[np.ndarray]) -> None:
    """A side view at least half as wide as it is tall, with few ticks, so labels never collide."""
    from matplotlib.ticker import MaxNLocator

    pts = np.vstack(outlines) * 100
    x_lo, x_hi = float(pts[:, 0].min()), float(pts[:, 0].max())
    z_hi = float(pts[:, 1].max())
    width = max(x_hi - x_lo, 0.5 * z_hi) * 1.15
    centre = 0.5 * (x_lo + x_hi)
    ax.set_xlim(centre - width / 2, centre + width / 2)
    ax.set_ylim(-0.03 * z_hi - 0.2, z_hi * 1.05)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=4, steps=[1, 2, 2.5, 5, 10]))
    ax.yaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))


def _save(fig: Any, path: str | Path) -> Path:
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight", pad_inches=0.15)
    plt.close(fig)
    return path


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
    legend: bool | None = None,
) -> None:
    """Side (x-z) and top (x-y) views. Colours default to the blocks' names (:func:`block_colours`); the legend
    (default: when some name is not a colour and there are no labels) names each block; ``highlight`` is hatched."""
    names = [b.name for b in tower.blocks]
    if colours is None:
        colours, all_named = block_colours(names)
        if legend is None:
            legend = not all_named and not labels
    outlines = block_outlines_xz(tower)
    handles = []
    for i, poly in enumerate(outlines):
        patch = ax_side.fill(poly[:, 0] * 100, poly[:, 1] * 100, facecolor=colours[i], edgecolor="black",
                             linewidth=2.0 if i == highlight else 0.8, alpha=0.9,
                             hatch="//" if i == highlight else None,
                             label=names[i] + (" (placed)" if i == highlight else ""))[0]
        handles.append(patch)
        if labels:
            c = poly.mean(axis=0) * 100
            ax_side.text(c[0], c[1], labels[i], ha="center", va="center", fontsize=7, color=_text_colour(colours[i]))
    ax_side.axhline(0, color="saddlebrown", linewidth=3)
    ax_side.set_aspect("equal")
    _tidy_side_axes(ax_side, outlines)
    if legend:
        ax_side.legend(handles=handles[::-1], fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                       borderaxespad=0.0, frameon=False)
    ax_side.set_xlabel("x (cm)")
    ax_side.set_ylabel("z (cm)")
    ax_side.set_title("side view")
    if ax_top is not None:
        for i, poly in enumerate(block_outlines_xy(tower)):
            closed = np.vstack([poly, poly[:1]]) * 100
            ax_top.fill(closed[:, 0], closed[:, 1], facecolor=colours[i], edgecolor="black",
                        alpha=0.35 + 0.6 * (i + 1) / tower.n_blocks, linewidth=2.0 if i == highlight else 0.8,
                        hatch="//" if i == highlight else None)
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
    ax.set_title(f"causes: necessary ones (PN >= 0.5) first, then by PNS ({answer['accepted']} consistent samples)",
                 fontsize=10)
    ax.legend(fontsize=8)
    if picture is not None:
        base = parse_tower(episode["tower"])
        placed = parse_block(episode["block"], field="block", require_position=False)
        blocks = base.blocks + (placed,)
        for col, world in enumerate(("factual", "counterfactual")):
            axw = fig.add_subplot(grid[0, 1 + col])
            w = picture[world]
            tower = Tower(tuple(b.with_pose(np.array(p)) for b, p in zip(blocks, w["final"])))
            draw_tower(axw, None, tower, labels=[b.name for b in blocks], highlight=len(blocks) - 1, legend=False)
            start = Tower(tuple(b.with_pose(np.array(p)) for b, p in zip(blocks, w["initial"])))
            for poly in block_outlines_xz(start):
                closed = np.vstack([poly, poly[:1]]) * 100
                axw.plot(closed[:, 0], closed[:, 1], color="grey", linestyle="--", linewidth=0.7)
            what = "factual" if world == "factual" else f"{picture['variable']} at nominal"
            axw.set_title(f"{what}: {'fell' if w['fell'] else 'stood'} (sample {picture['sample']})", fontsize=10)
    summary = answer.get("summary", "")
    fig.suptitle("\n".join(_wrap(summary, 150)[:3]), fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.88))
    return _save(fig, path)


def _wrap(text: str, width: int) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width)


def placement_tower(tower: Tower, answer: dict[str, Any]) -> Tower:
    """The observed tower with the new block at the answer's chosen pose."""
    from .tower import parse_block

    ch = answer["chosen"]
    block = parse_block({**answer["block"], "position": [ch["x"], ch["y"], ch["z"]], "orientation": ch["orientation"]})
    return tower.with_block(block)


def placement_picture(tower: Tower, answer: dict[str, Any], path: str | Path, title: str | None = None) -> Path:
    """Heatmap of P(stable) over the candidate grid beside side and top views with the block placed.

    The heatmap is drawn in world x, y (cm) over the support's top face, cells laid
    out in the support's frame; for several candidate yaws, the chosen yaw's grid.
    Cleared candidates carry a white dot, the chosen position a red cross.
    """
    plt = _pyplot()
    grid = answer["grid"]
    n = grid["n"]
    frame = grid["frame"]
    hu, hv = frame["half_extents"]
    c, s = np.cos(frame["yaw"]), np.sin(frame["yaw"])
    cands = grid["candidates"]
    chosen = answer["chosen"]
    yaw_rel = min({g["yaw_rel"] for g in cands}, key=lambda y: abs((chosen["yaw"] - frame["yaw"]) - y))
    sel = [g for g in cands if g["yaw_rel"] == yaw_rel]
    p = np.array([g["p"] for g in sel]).reshape(n, n)  # rows: v, columns: u
    edges_u = np.linspace(-hu, hu, n + 1)
    edges_v = np.linspace(-hv, hv, n + 1)
    uu, vv = np.meshgrid(edges_u, edges_v)
    wx = (frame["x"] + uu * c - vv * s) * 100
    wy = (frame["y"] + uu * s + vv * c) * 100

    fig = plt.figure(figsize=(13, 4.8))
    ax_heat = fig.add_subplot(1, 3, 1)
    ax_side = fig.add_subplot(1, 3, 2)
    ax_top = fig.add_subplot(1, 3, 3)
    cmap = plt.get_cmap("RdYlGn")
    mesh = ax_heat.pcolormesh(wx, wy, p, cmap=cmap, vmin=0.0, vmax=1.0, shading="flat")
    fig.colorbar(mesh, ax=ax_heat, label="P(stable)", shrink=0.85)
    support = tower.blocks[grid["support_index"]]
    outline = block_outlines_xy(Tower((support,)))[0]
    closed = np.vstack([outline, outline[:1]]) * 100
    ax_heat.plot(closed[:, 0], closed[:, 1], color="black", linewidth=1.5, label=f"top face of {support.name}")
    cleared = [g for g in sel if g["cleared"]]
    if cleared:
        ax_heat.scatter([g["x"] * 100 for g in cleared], [g["y"] * 100 for g in cleared], s=10, c="white",
                        edgecolors="black", linewidths=0.4, label=f"cleared ({len(cleared)})", zorder=3)
    ax_heat.plot(chosen["x"] * 100, chosen["y"] * 100, marker="x", color="red", markersize=14, markeredgewidth=3,
                 label="chosen", zorder=4, linestyle="none")
    ax_heat.set_aspect("equal")
    ax_heat.set_xlabel("x (cm)")
    ax_heat.set_ylabel("y (cm)")
    ax_heat.set_title(f"P(stable), {n}x{n} grid, threshold {answer['threshold']:g}")
    ax_heat.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, fontsize=7, frameon=False)

    placed = placement_tower(tower, answer)
    draw_tower(ax_side, ax_top, placed, highlight=placed.n_blocks - 1, legend=True)
    ax_top.plot(chosen["x"] * 100, chosen["y"] * 100, marker="x", color="black", markersize=8)
    lo, hi = chosen["ci"]
    what = "chosen" if answer["cleared"] else "NO candidate cleared; best"
    fig.suptitle(
        (title + ": " if title else "")
        + f"{what} pose P(stands) = {chosen['p_stable']:.3f} [{lo:.3f}, {hi:.3f}] ({answer['strategy']}, "
        f"{answer.get('rollouts_simulated', answer['rollouts'])} rollouts, {'adaptive' if answer['adaptive'] else 'exhaustive'})"
    )
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    return _save(fig, path)


def stability_picture(tower: Tower, answer: dict[str, Any], path: str | Path, title: str | None = None) -> Path:
    """Side and top view with each block coloured by its probability of falling."""
    plt = _pyplot()
    fig, (ax_side, ax_top) = plt.subplots(1, 2, figsize=(9, 4.5), layout="constrained")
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
    return _save(fig, path)


def sequence_tower(tower: Tower, answer: dict[str, Any]) -> Tower:
    """The observed tower with every planned block at its nominal pose (the sequence query's plan)."""
    from .tower import parse_block

    by_name = {b["name"]: b for b in answer["blocks"]}
    out = tower
    for step in answer["plan"]:
        spec = by_name[step["block"]]
        out = out.with_block(parse_block({**spec, "position": [step["x"], step["y"], step["z"]],
                                          "orientation": step["orientation"]}))
    return out


def sequence_picture(tower: Tower, answer: dict[str, Any], path: str | Path, title: str | None = None) -> Path:
    """Side and top views of the planned tower, each planned block coloured by its P(step), labelled with its
    step number; the first step (the one to execute) hatched."""
    plt = _pyplot()
    planned = sequence_tower(tower, answer)
    fig, (ax_side, ax_top) = plt.subplots(1, 2, figsize=(10, 4.8), layout="constrained")
    cmap = plt.get_cmap("RdYlGn")
    n0 = tower.n_blocks
    colours = ["lightgrey"] * n0 + [cmap(s["p_step"]) for s in answer["plan"]]
    labels = [b.name for b in tower.blocks] + [f"{s['step'] + 1}: {s['block']}\n{s['p_step']:.2f}"
                                               for s in answer["plan"]]
    draw_tower(ax_side, ax_top, planned, colours, labels, highlight=n0 if answer["plan"] else None)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    fig.colorbar(sm, ax=[ax_side, ax_top], label="P(step stands | the steps before stood)", shrink=0.8)
    p = answer.get("p_complete")
    fig.suptitle((title + ": " if title else "") + f"{answer['steps_planned']} step(s), {answer['order']} order, "
                 + (f"P(whole sequence) = {p:.3f}, " if p is not None else "")
                 + f"{answer['search']['rollouts_search']} rollouts; step 1 (hatched) is executed now")
    return _save(fig, path)
