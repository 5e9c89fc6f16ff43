"""What this machine's CPU can run natively: its model and the instruction sets reduced precision needs.

bf16 is only fast on a CPU with AMX or AVX512-BF16; elsewhere oneDNN and ATen emulate it with
float32 arithmetic plus conversions, which is slower than float32 itself (on an AVX512 Xeon
without either, the unreduced ViT-S/14 forward takes about 3x as long in bf16 autocast as in
float32: docs/reports/deployment.md, "A CPU without native bf16"). Speed figures are only comparable on the
same CPU, so every benchmark title names it, and asking for an emulated precision warns.
"""

from __future__ import annotations

import functools
import platform
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class CpuInfo:
    """model: the CPU's name; isa: ATen's vector level ("AVX512", "AVX2", "DEFAULT", ...);
    the flags: what reduced precision runs on (AMX tiles for bf16, AMX-FP16, AVX512-BF16)."""

    model: str
    isa: str
    amx_bf16: bool
    amx_fp16: bool
    avx512_bf16: bool

    def native(self, dtype: torch.dtype) -> bool:
        """Whether ``dtype`` matmuls run in hardware here (float32 always does)."""
        if dtype == torch.bfloat16:
            return self.amx_bf16 or self.avx512_bf16
        if dtype == torch.float16:
            return self.amx_fp16
        return True

    def native_precisions(self) -> list[str]:
        """The precisions whose matmuls run in hardware here, e.g. ["fp32", "bf16"]."""
        return ["fp32"] + [n for d, n in ((torch.bfloat16, "bf16"), (torch.float16, "fp16")) if self.native(d)]

    def summary(self) -> str:
        """One line for table titles, e.g. "Intel(R) Xeon(R) ... @ 2.00GHz, AVX512, AMX bf16"."""
        if self.amx_bf16:
            bf16 = "AMX bf16" + (" + fp16" if self.amx_fp16 else "")
        elif self.avx512_bf16:
            bf16 = "AVX512-BF16"
        else:
            bf16 = "no native bf16"
        return f"{self.model}, {self.isa}, {bf16}"


def _model_name() -> str:
    try:  # Linux names the CPU here; platform.processor() often says only "x86_64" or nothing
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def _flag(name: str) -> bool:
    probe = getattr(torch.cpu, name, None)  # private helpers of torch.cpu, present since torch 2.3
    return bool(probe()) if probe is not None else False


@functools.lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """This process's CPU (read once)."""
    return CpuInfo(
        model=_model_name(),
        isa=torch.backends.cpu.get_cpu_capability(),
        amx_bf16=_flag("_is_amx_tile_supported"),
        amx_fp16=_flag("_is_amx_fp16_supported"),
        avx512_bf16=_flag("_is_avx512_bf16_supported"),
    )


DTYPE_NAMES = {torch.bfloat16: "bf16", torch.float16: "fp16"}


def emulation_warning(device: torch.device | str, dtype: torch.dtype | None,
                      info: CpuInfo | None = None) -> str | None:
    """A warning when ``dtype`` on ``device`` runs emulated (a CPU without AMX/AVX512-BF16 for bf16,
    without AMX-FP16 for fp16); None where it runs natively, on GPUs, and for float32."""
    if dtype is None or dtype not in DTYPE_NAMES or torch.device(device).type != "cpu":
        return None
    info = info or cpu_info()
    if info.native(dtype):
        return None
    name = DTYPE_NAMES[dtype]
    if dtype == torch.bfloat16:
        lacks, pays = "neither AMX nor AVX512-BF16", "bf16 pays on CPUs with AMX (Xeon 4th gen and newer) or AVX512-BF16"
    else:
        lacks, pays = "no AMX-FP16", "fp16 is for GPUs"
    return (f"this CPU ({info.model}) has {lacks}: {name} runs emulated here, usually slower than fp32 "
            f"(use fp32 on this machine; {pays})")
