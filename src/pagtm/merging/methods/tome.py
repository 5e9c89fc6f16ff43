"""ToMe (Bolya et al., ICLR 2023): bipartite soft matching on the cosine of head-averaged keys,
size-weighted average merge, proportional attention. The base class is exactly this."""

from ..base import ReductionMethod
from ..registry import register


@register
class ToMe(ReductionMethod):
    name = "tome"
    label = "ToMe"
    style = ("tab:blue", "o")
    order = 10
    defaults = {"size_weighted": True, "prop_attn": True}  # ToMe's size-weighted average, proportional attention
