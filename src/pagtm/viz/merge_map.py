"""Merge maps: every original patch coloured by the token it ended in (Fig. 5 and 6)."""

from __future__ import annotations

import colorsys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .. import merging
from ..models import preprocess
from .save import save_figure


def group_colors(n: int) -> np.ndarray:
    """n clearly different RGB colours [n, 3] uint8, all distinct: hues spaced by the golden
    ratio, saturation and value cycling so that neighbouring ids never look alike."""
    out = np.zeros((n, 3), dtype=np.uint8)
    seen = set()
    for i in range(n):
        h = (i * 0.618033988749895) % 1.0
        s = (0.45, 0.75, 0.95)[i % 3]
        v = (0.95, 0.75, 0.55)[(i // 3) % 3]
        rgb = tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(h, s, v))
        while rgb in seen:  # rounding collision: nudge until unique
            rgb = ((rgb[0] + 1) % 256, rgb[1], rgb[2])
        seen.add(rgb)
        out[i] = rgb
    return out


def merge_map_rgb(assign: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """assign: [N] token id of every patch -> [h, w, 3] uint8, one colour per token."""
    assign = np.asarray(assign)
    ids, inverse = np.unique(assign, return_inverse=True)
    return group_colors(len(ids))[inverse].reshape(grid[0], grid[1], 3)


def _borders(assign_grid: np.ndarray) -> np.ndarray:
    """[h, w] bool: patches whose right or lower neighbour belongs to another token."""
    b = np.zeros_like(assign_grid, dtype=bool)
    b[:, :-1] |= assign_grid[:, :-1] != assign_grid[:, 1:]
    b[:-1, :] |= assign_grid[:-1, :] != assign_grid[1:, :]
    return b


def _upsample(a: np.ndarray, patch: int) -> np.ndarray:
    return np.repeat(np.repeat(a, patch, axis=0), patch, axis=1)


def run_merge(model, image: torch.Tensor, method: str, r: float, kernels: str | dict | None = None, **options):
    """Patch (along the ``kernels`` request), run one image [3, H, W], return the TokenState with history."""
    with merging.patched(model, method, r, record=True, kernels=kernels, **options), torch.inference_mode():
        model.forward_features(image[None])
        return merging.last_state(model)


def open_image(path: str | Path) -> Image.Image:
    """The RGB image at ``path`` (:mod:`pagtm.models.images`' rule), or an ImageError naming the file."""
    from ..models.images import open_rgb

    return open_rgb(path)


def input_size(wh: tuple[int, int], size: int, square: bool = False, patch: int = 14) -> tuple[int, int]:
    """(H, W) the model sees: size x size, or height ``size`` with the width that keeps the aspect
    ratio (rounded to a multiple of the patch size)."""
    from ..models.preprocess import nearest_multiple

    if square:
        return size, size
    w, h = wh
    return size, nearest_multiple(int(round(size * w / h)), patch)


def show(model, image_path: str | Path, methods: list[str], r: float, out: str | Path, size: int = 322,
         layers: tuple[int, ...] = (3, 6, 12), options: dict | None = None, square: bool = False,
         kernels: str | dict | None = None) -> Path:
    """One row per method: input | merge groups | tokens kept intact | one panel per layer in
    ``layers``: PAGTM's attention importance (protected tokens outlined), or for the other
    methods the merge groups entering that block."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    options = options or {}
    pil = open_image(image_path)
    hw = input_size(pil.size, size, square)
    tensor = preprocess(pil, size=hw)
    h, w = hw[0] // 14, hw[1] // 14
    shown = np.asarray(pil.resize((w * 14, h * 14), Image.BICUBIC)).astype(np.float32) / 255
    cols = 3 + len(layers)
    aspect = w / h
    fig = Figure(figsize=(2.9 * aspect * cols + 0.6, 3.1 * len(methods) + 0.7))
    axes = fig.subplots(len(methods), cols, squeeze=False)
    for row, method in zip(axes, methods):
        state = run_merge(model, tensor, method, r, kernels, **options)
        assign = state.assign[0].numpy()
        grid_ids = assign.reshape(h, w)
        left = int(state.size.shape[1])
        intact = (state.size[0] == 1).numpy()[grid_ids]  # patches whose token holds only them
        kept = shown * np.where(_upsample(intact, 14)[..., None], 1.0, 0.25)
        row[0].imshow(shown)
        row[0].set_title("input", fontsize=10)
        row[1].imshow(_groups(shown, grid_ids))
        row[1].set_title(f"{method}, r={r:g}: {left} tokens", fontsize=10)
        row[2].imshow(kept)
        row[2].set_title(f"kept intact: {int(intact.sum())} patches", fontsize=10)
        records = {rec["layer"]: rec for rec in state.history}
        for ax, layer in zip(row[3:], layers):
            rec = records.get(layer)
            if rec is None:  # this block removed nothing (schedule) or is past the last merge
                ax.imshow(shown * 0.35)
                ax.set_title(f"block {layer}: no merge", fontsize=10)
                continue
            token_map = rec["energy"] if rec.get("energy") is not None else rec["importance"]
            if token_map is None:
                ax.imshow(_groups(shown, rec["assign"][0].numpy().reshape(h, w)))
                ax.set_title(f"groups entering block {layer}", fontsize=10)
                continue
            imp = token_map[0][rec["assign"][0]].reshape(h, w).float().numpy()
            ax.imshow(shown)
            im = ax.imshow(_upsample(imp, 14), cmap="inferno", alpha=0.6)
            bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
            bar.ax.tick_params(labelsize=6)
            prot = rec["protected"]
            kind = "energy" if rec.get("energy") is not None else merging.registry.method_class(method).importance_label(
                merging.MergeConfig.from_options(method, r, **options))
            title = f"{kind}, block {layer}"
            if prot is not None:
                title += f" ({int(prot[0].sum())} prot.)"
                mask = prot[0][rec["assign"][0]].reshape(h, w).numpy()
                ax.contour(_upsample(mask, 14).astype(float), levels=[0.5], colors="cyan", linewidths=0.6)
            ax.set_title(title, fontsize=10)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    legend = [
        Patch(facecolor="0.5", edgecolor="black", label="merge groups: one colour per token, black borders"),
        Patch(facecolor="0.15", label="kept intact: dimmed patches were merged with others"),
        Line2D([], [], color="cyan", linewidth=1.2, label="protected tokens (PAGTM, top attention)"),
        Patch(facecolor="#f3a45b", label="importance: attention received (colour bar, per panel)"),
    ]
    fig.legend(handles=legend, loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.suptitle(f"{Path(image_path).name} at {hw[0]}x{hw[1]}: merge groups after the last block", fontsize=11)
    fig.tight_layout(rect=(0, 0.08, 1, 1 - 0.35 / fig.get_figheight()))  # room for the title above row 1
    return save_figure(fig, out, dpi=90)


def _groups(shown: np.ndarray, grid_ids: np.ndarray) -> np.ndarray:
    """The image tinted by merge group, group borders in black."""
    h, w = grid_ids.shape
    colors = _upsample(merge_map_rgb(grid_ids.reshape(-1), (h, w)), 14).astype(np.float32) / 255
    overlay = 0.45 * shown + 0.55 * colors
    overlay[_borders(_upsample(grid_ids, 14))] = 0.0
    return overlay
