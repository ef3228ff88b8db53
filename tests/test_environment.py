"""The numeric environment a run records: library versions, SIMD levels, threads and the
variables that cap them (gcsa_hloc.environment)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from gcsa_hloc.environment import KERNEL_VARIABLES, numeric_environment, numpy_simd, summary


def test_the_environment_follows_threads_and_kernel_variables(monkeypatch):
    for name in KERNEL_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    env = numeric_environment()
    assert env["variables"] == {}
    assert env["torch"] == torch.__version__ and env["numpy"] == np.__version__
    assert env["torch_cpu_kernels"] == torch.backends.cpu.get_cpu_capability()
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "default")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("UNRELATED", "x")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        env = numeric_environment()
    finally:
        torch.set_num_threads(threads)
    assert env["variables"] == {"ATEN_CPU_CAPABILITY": "default", "OMP_NUM_THREADS": "1"}
    assert env["torch_threads"] == 1
    line = summary()
    assert line.startswith(f"torch {torch.__version__} {env['torch_cpu_kernels']}, ")
    assert line.endswith("; ATEN_CPU_CAPABILITY=default OMP_NUM_THREADS=1")


def test_numpy_simd_is_one_of_numpys_dispatch_targets():
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    level = numpy_simd()
    assert level == "baseline" or (level in __cpu_dispatch__ and __cpu_features__[level])


def test_the_avx2_kernels_file_caps_every_library():
    """docs/results/kernels-avx2.sh, sourced: no library computes with AVX-512 code, torch
    with 2 threads (on any machine; the caps of oneDNN and MKL are only named, they report
    nothing back)."""
    root = Path(__file__).resolve().parents[1]
    script = ("import json; from gcsa_hloc.environment import numeric_environment; "
              "print(json.dumps(numeric_environment()))")
    proc = subprocess.run(
        ["bash", "-c", f'. docs/results/kernels-avx2.sh && "{sys.executable}" -c "$0"', script],
        cwd=root, capture_output=True, text=True, timeout=120,
        env={k: v for k, v in os.environ.items() if k not in KERNEL_VARIABLES})
    assert proc.returncode == 0, proc.stderr
    env = json.loads(proc.stdout)
    assert env["torch_cpu_kernels"] in ("AVX2", "DEFAULT")
    assert env["numpy_simd"] not in ("X86_V4", "AVX512_ICL", "AVX512_SPR")
    assert all(t.endswith("?") for t in env["opencv_cpu"].split() if "AVX512" in t)
    assert env["torch_threads"] == 2
    assert {"ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS"} <= set(env["variables"])
