"""ToMe (Bolya et al., ICLR 2023): bipartite soft matching on the cosine of head-averaged keys,
size-weighted average merge, proportional attention, and the token order its code leaves
(facebookresearch/ToMe ``tome/merge.py``: ``cat([unmerged sources, destinations])``). The base
class is exactly this."""

from ..base import ReductionMethod
from ..registry import register


@register
class ToMe(ReductionMethod):
    name = "tome"
    label = "ToMe"
    style = ("tab:blue", "o")
    order = 10
    # ToMe's size-weighted average, proportional attention and the order its merge leaves tokens in
    defaults = {"size_weighted": True, "prop_attn": True, "token_order": "tome"}
    readings = {"original order": {"token_order": "original"}}  # pagtm <= 0.12's choice, for ``ablate --readings``
