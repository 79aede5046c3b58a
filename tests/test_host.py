"""`dtlib.core.host`: the machine a checkpoint records."""

import platform

from dtlib.core.host import cpu_model, host_info


def test_cpu_model_reads_the_model_name_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu\n")
    assert cpu_model(info) == "AMD EPYC 7B13"


def test_cpu_model_falls_back_to_platform_without_cpuinfo(tmp_path):
    assert cpu_model(tmp_path / "missing") == platform.processor()


def test_host_info_names_the_versions():
    import torch

    info = host_info()
    assert info["python"] == platform.python_version() and info["torch"] == torch.__version__
    assert isinstance(info["cpu"], str) and info["cores"] >= 1 and info["torch_threads"] >= 1
    assert info["cpu_capability"] == torch.backends.cpu.get_cpu_capability()  # e.g. "AVX2" or "AVX512"
    assert info["native_bf16"] is (torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
