import torch

from pagtm.kernels import cpu as machine
from pagtm.kernels.cpu import CpuInfo, cpu_info, emulation_warning
from pagtm.bench.report import environment, machine_label

SKYLAKE = CpuInfo(model="Xeon Skylake", isa="AVX512", amx_bf16=False, amx_fp16=False, avx512_bf16=False)
COOPER = CpuInfo(model="Xeon Cooper Lake", isa="AVX512", amx_bf16=False, amx_fp16=False, avx512_bf16=True)
SAPPHIRE = CpuInfo(model="Xeon Sapphire Rapids", isa="AVX512", amx_bf16=True, amx_fp16=False, avx512_bf16=True)


def test_native_precisions_follow_the_flags():
    assert not SKYLAKE.native(torch.bfloat16) and not SKYLAKE.native(torch.float16)
    assert COOPER.native(torch.bfloat16) and not COOPER.native(torch.float16)
    assert SAPPHIRE.native(torch.bfloat16)
    assert all(c.native(torch.float32) for c in (SKYLAKE, COOPER, SAPPHIRE))
    assert SKYLAKE.summary() == "Xeon Skylake, AVX512, no native bf16"
    assert COOPER.summary().endswith("AVX512-BF16")
    assert SAPPHIRE.summary().endswith("AMX bf16")


def test_emulated_precision_warns_and_names_the_fix():
    text = emulation_warning("cpu", torch.bfloat16, SKYLAKE)
    assert "Xeon Skylake" in text and "neither AMX nor AVX512-BF16" in text and "use fp32" in text
    assert "no AMX-FP16" in emulation_warning("cpu", torch.float16, COOPER)
    assert emulation_warning("cpu", torch.bfloat16, COOPER) is None  # native: nothing to say
    assert emulation_warning("cpu", torch.bfloat16, SAPPHIRE) is None
    assert emulation_warning("cpu", torch.float32, SKYLAKE) is None
    assert emulation_warning("cpu", None, SKYLAKE) is None
    assert emulation_warning("cuda", torch.float16, SKYLAKE) is None  # the CPU's flags say nothing of a GPU


def test_this_cpu_is_read_and_named_in_benchmark_titles():
    info = cpu_info()
    assert info.model and info.isa == torch.backends.cpu.get_cpu_capability()
    assert info.avx512_bf16 == torch.cpu._is_avx512_bf16_supported()
    assert info.amx_bf16 == torch.cpu._is_amx_tile_supported()
    env = environment()
    assert env["cpu"] == info.summary() and env["cpu_flags"]["avx512_bf16"] == info.avx512_bf16
    if env["cuda"] is None:
        assert machine_label(env) == info.summary()
    # JSON written by older versions has no "cpu": the label falls back to what they recorded
    assert machine_label({"cuda": None, "processor": "x86_64"}) == "x86_64"


def test_cli_warns_when_bf16_is_emulated(monkeypatch, tmp_path):
    from click.testing import CliRunner

    from pagtm.cli import main

    monkeypatch.setattr(machine, "cpu_info", lambda: SKYLAKE)
    args = ["bench", "--methods", "tome", "--r", "0.5", "--size", "56", "--batch-size", "1",
            "--no-time", "--out", str(tmp_path / "b")]
    res = CliRunner().invoke(main, args + ["--dtype", "bf16"])
    assert res.exit_code == 0, res.output
    assert "warning: this CPU (Xeon Skylake) has neither AMX nor AVX512-BF16" in res.output
    res = CliRunner().invoke(main, args)  # fp32: nothing to warn about
    assert res.exit_code == 0 and "warning: this CPU" not in res.output
    res = CliRunner().invoke(main, args + ["--dtype", "bf16", "--runtime", "openvino"])  # FLOPs only: no export
    assert res.exit_code == 0, res.output
    assert "neither AMX nor AVX512-BF16" in res.output and "OpenVINO's emulated bf16 is far slower" in res.output
    monkeypatch.setattr(machine, "cpu_info", lambda: SAPPHIRE)
    res = CliRunner().invoke(main, args + ["--dtype", "bf16"])
    assert res.exit_code == 0 and "warning: this CPU" not in res.output


def test_kernel_command_names_the_cpu_and_what_it_emulates(monkeypatch):
    from click.testing import CliRunner

    from pagtm.cli import main

    monkeypatch.setenv("PAGTM_KERNELS", "torch")  # said before anything is built, whether it builds or not
    monkeypatch.setattr(machine, "cpu_info", lambda: SKYLAKE)
    res = CliRunner().invoke(main, ["kernel"])
    assert res.exit_code == 0, res.output
    assert "CPU: Xeon Skylake, AVX512, no native bf16" in res.output
    assert "bf16: this CPU (Xeon Skylake)" in res.output and "fp16: this CPU (Xeon Skylake)" in res.output
    monkeypatch.setattr(machine, "cpu_info", lambda: SAPPHIRE)
    res = CliRunner().invoke(main, ["kernel"])
    assert "CPU: Xeon Sapphire Rapids, AVX512, AMX bf16" in res.output
    assert "bf16: this CPU" not in res.output and "fp16: this CPU (Xeon Sapphire Rapids)" in res.output
