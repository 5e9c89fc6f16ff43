"""ToMe (Bolya et al., ICLR 2023): bipartite soft matching on the cosine of head-averaged keys,
size-weighted average merge, proportional attention. The base class is exactly this."""

from .base import ReductionMethod


class ToMe(ReductionMethod):
    name = "tome"
