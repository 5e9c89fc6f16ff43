"""pagtm: training-free token merging for DINOv2 visual place recognition.

    import pagtm
    model = pagtm.models.load("dinov2_vits14")     # embedded DINOv2 ViT-S/14, offline
    pagtm.apply(model, method="pagtm", r=0.5)       # or "tome", "tofu", ...; kernels="auto" by default
    feats = model.forward_features(images)          # fewer patch tokens
    pagtm.warm_up(model, size=322, batch=1)         # every shape of that input, before the first frame
    state = pagtm.last_state(model)                 # sizes, positions, source map
    pagtm.remove(model)
"""

from . import kernels, merging, models
from .merging import MergeConfig, context, last_state, patched, remove, unmerge, unmerge_to_grid
from .models.warmup import warm_up


def apply(model, method: str = "pagtm", r: float | None = 0.5, kernels=None, config=None, **options):
    """:func:`pagtm.merging.apply`; ``config``: instead, the path of a ``config.json`` written by
    ``pagtm tune``, whose method, r and options are applied (its input side and precision are the
    caller's to use: ``pagtm.vpr.tune.TunedConfig.load``). Read here, above merging and vpr, so that
    merging knows nothing of the tuner."""
    if config is not None:
        from .vpr.tune import TunedConfig

        return TunedConfig.load(config).apply(model, kernels)
    return merging.apply(model, method, r, kernels, **options)


__version__ = "0.23.1"
__all__ = ["MergeConfig", "apply", "context", "kernels", "last_state", "merging", "models", "patched", "remove",
           "unmerge", "unmerge_to_grid", "warm_up"]
