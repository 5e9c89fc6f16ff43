"""Cost of token reduction: FLOPs (torch.utils.flop_counter), throughput, memory, tokens per layer."""

from .flops import FlopReport, count_flops
from .report import bench, markdown_table
from .throughput import Config, Timing, peak_memory, time_configs

__all__ = ["Config", "FlopReport", "Timing", "bench", "count_flops", "markdown_table", "peak_memory", "time_configs"]
