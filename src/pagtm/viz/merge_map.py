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


def run_merge(model, image: torch.Tensor, method: str, r: float, **options):
    """Patch, run one image [3, H, W], return (TokenState with history, grid)."""
    merging.apply(model, method, r, record=True, **options)
    try:
        with torch.inference_mode():
            model.forward_features(image[None])
        state = merging.last_state(model)
    finally:
        merging.remove(model)
    return state


def show(model, image_path: str | Path, methods: list[str], r: float, out: str | Path, size: int = 322,
         layers: tuple[int, ...] = (3, 6, 12), options: dict | None = None) -> Path:
    """One row per method: input | merge groups | tokens kept intact | PAGTM importance maps."""
    import matplotlib.pyplot as plt

    options = options or {}
    pil = Image.open(image_path).convert("RGB")
    tensor = preprocess(pil, size=size)
    h, w = tensor.shape[1] // 14, tensor.shape[2] // 14
    shown = np.asarray(pil.resize((w * 14, h * 14), Image.BICUBIC)).astype(np.float32) / 255
    n_imp = len(layers) if "pagtm" in methods else 0
    cols = 3 + n_imp
    fig, axes = plt.subplots(len(methods), cols, figsize=(3.2 * cols, 3.3 * len(methods)), squeeze=False)
    for row, method in zip(axes, methods):
        state = run_merge(model, tensor, method, r, **options)
        assign = state.assign[0].numpy()
        grid_ids = assign.reshape(h, w)
        left = int(state.size.shape[1])
        colors = _upsample(merge_map_rgb(assign, (h, w)), 14).astype(np.float32) / 255
        overlay = 0.45 * shown + 0.55 * colors
        overlay[_borders(_upsample(grid_ids, 14))] = 0.0
        intact = (state.size[0] == 1).numpy()[grid_ids]  # patches whose token holds only them
        kept = shown * np.where(_upsample(intact, 14)[..., None], 1.0, 0.25)
        row[0].imshow(shown)
        row[0].set_title("input", fontsize=10)
        row[1].imshow(overlay)
        row[1].set_title(f"{method}, r={r:g}: {left} tokens", fontsize=10)
        row[2].imshow(kept)
        row[2].set_title(f"kept intact: {int(intact.sum())} patches", fontsize=10)
        records = {rec["layer"]: rec for rec in state.history}
        for j, layer in enumerate(layers):
            ax = row[3 + j] if n_imp else None
            if ax is None:
                continue
            rec = records.get(layer)
            if method != "pagtm" or rec is None or rec["importance"] is None:
                ax.axis("off")
                ax.text(0.5, 0.5, "no importance\n(layers 1-2 or not PAGTM)" if method == "pagtm" else "",
                        ha="center", va="center", fontsize=9, transform=ax.transAxes)
                continue
            imp = rec["importance"][0][rec["assign"][0]].reshape(h, w).numpy()
            ax.imshow(shown)
            ax.imshow(_upsample(imp, 14), cmap="inferno", alpha=0.6)
            prot = rec["protected"]
            title = f"importance, layer {layer}"
            if prot is not None:
                title += f" ({int(prot[0].sum())} protected)"
                mask = prot[0][rec["assign"][0]].reshape(h, w).numpy()
                ax.contour(_upsample(mask, 14).astype(float), levels=[0.5], colors="cyan", linewidths=0.6)
            ax.set_title(title, fontsize=10)
        for ax in row:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{Path(image_path).name}: merge groups after the last block", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, out, dpi=110)
