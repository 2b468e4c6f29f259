"""The perception picture: the image with what was detected and the reconstructed tower drawn into it,
beside side and top views of that tower."""

from __future__ import annotations

from pathlib import Path
import numpy as np

from ..pictures import _pyplot, draw_tower
from .detection import Perception
from .frames import Transform
from .rendering import colour_rgba

_EDGES = [(0, 1), (0, 2), (0, 4), (1, 3), (1, 5), (2, 3), (2, 6), (3, 7), (4, 5), (4, 6), (5, 7), (6, 7)]


def project_table_points(perception: Perception, points_table: np.ndarray) -> np.ndarray:
    """Pixel positions ``(n, 2)`` of table-frame points in the perceived image (with the lens distortion)."""
    import cv2

    k = perception.camera.intrinsics  # type: ignore[union-attr]
    camera_from_table = perception.reconstruction.view.table_from_camera.inverse()
    pts = camera_from_table.apply(points_table)
    px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k.matrix(), k.distortion_array())
    return px.reshape(-1, 2)


def perception_picture(perception: Perception, path: str | Path, title: str | None = None) -> Path:
    """Image with detections (block markers in their block's colour, board markers grey, unknown red) and the
    reconstructed blocks' edges, beside the side and top views of the reconstructed tower."""
    plt = _pyplot()
    rec = perception.reconstruction
    tower = rec.tower
    names = [b.name for b in tower.blocks]
    cmap = plt.get_cmap("tab10")
    colour_of = {b.name: b.colour for b in perception.catalog.blocks} if perception.catalog is not None else {}
    colours = [colour_rgba(colour_of[n]) if colour_of.get(n) else cmap(i % 10) for i, n in enumerate(names)]
    has_image = perception.image is not None
    fig = plt.figure(figsize=(15 if has_image else 10, 5))
    grid = fig.add_gridspec(1, 3 if has_image else 2, width_ratios=[1.7, 1, 1] if has_image else [1, 1])
    col = 0
    if has_image:
        ax = fig.add_subplot(grid[0, 0])
        ax.imshow(perception.image)
        block_of_marker = {m: b.name for b in rec.blocks for m in b.markers}
        for d in perception.detections:
            c = np.vstack([d.corners_px, d.corners_px[:1]])
            label = f"{d.key} ({d.key.dictionary})"
            if d.role == "board":
                ax.plot(c[:, 0], c[:, 1], color="0.55", linewidth=0.8)
                continue
            name = next((v for k, v in block_of_marker.items() if k.startswith(f"{d.key} ")), None)
            colour = colours[names.index(name)] if name in names else "red"
            ax.plot(c[:, 0], c[:, 1], color=colour if d.role == "block" else "red", linewidth=1.6)
            ax.plot(*d.corners_px[0], marker="o", markersize=2.5, color="white")
            ax.text(*d.corners_px.mean(axis=0), str(d.key.id) if d.role == "block" else label, color="white",
                    fontsize=6, ha="center", va="center", bbox={"facecolor": "black", "alpha": 0.5, "pad": 0.5,
                                                                  "linewidth": 0})
        corners = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (-0.5, 0.5)])
        for i, b in enumerate(tower.blocks):
            pose = Transform.from_pose(b.position_m, b.orientation_xyzw)
            px = project_table_points(perception, pose.apply(corners * np.array(b.size_m)))
            for a, e in _EDGES:
                ax.plot(px[[a, e], 0], px[[a, e], 1], color="cyan", linewidth=0.7, alpha=0.9)
        axes_px = project_table_points(perception, np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]))
        for k, colour in ((1, "red"), (2, "lime"), (3, "blue")):
            ax.plot(axes_px[[0, k], 0], axes_px[[0, k], 1], color=colour, linewidth=1.5)
        h, w = perception.image.shape[:2]
        if perception.detections:  # zoom onto what was detected
            pts = np.vstack([d.corners_px for d in perception.detections])
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            pad = 0.15 * (hi - lo) + 20
            ax.set_xlim(max(0, lo[0] - pad[0]), min(w, hi[0] + pad[0]))
            ax.set_ylim(min(h, hi[1] + pad[1]), max(0, lo[1] - pad[1]))
        else:
            ax.set_xlim(0, w)
            ax.set_ylim(h, 0)
        ax.set_axis_off()
        n_block = sum(d.role == "block" for d in perception.detections)
        ax.set_title(f"{n_block} block markers, {sum(d.role == 'board' for d in perception.detections)} board markers; "
                     "reconstruction in cyan, table axes x y z", fontsize=9)
        col = 1
    ax_side = fig.add_subplot(grid[0, col])
    ax_top = fig.add_subplot(grid[0, col + 1])
    labels = [f"{b.name}" for b in tower.blocks]
    draw_tower(ax_side, ax_top, tower, colours, labels)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

