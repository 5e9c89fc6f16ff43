"""ToFu (Kim et al., WACV 2024): ToMe's matching (and the token order ToMe's code leaves); the
first blocks prune the chosen sources, later blocks merge them with MLERP (norm-preserving
average). No official code is public; this follows the paper on ToMe's code."""

from ..base import ReductionMethod
from ..config import Option
from ..matching import MergeFn, mlerp, prune
from ..registry import register


@register
class ToFu(ReductionMethod):
    name = "tofu"
    label = "ToFu"
    style = ("tab:red", "s")
    # built on ToMe's matching, sizes, proportional attention and token order
    defaults = {"size_weighted": True, "prop_attn": True, "token_order": "tome"}
    readings = {"original order": {"token_order": "original"}}
    order = 20
    options = {"prune_layers": Option(None, "int", "leading blocks that prune instead of merging "
                                      "(None: the first half)", low=0, none_ok=True, blocks=True)}

    @property
    def prune_layers(self) -> int:
        return self.depth // 2 if self.cfg.prune_layers is None else self.cfg.prune_layers

    def merge_fn(self, layer: int) -> MergeFn:
        return prune if layer < self.prune_layers else mlerp
