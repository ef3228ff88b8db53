"""What decides a run's floating-point results besides its inputs and seeds: the versions of the
numeric libraries, the SIMD level each of them computes with, and torch's thread count (the
training's reductions depend on it). The main job records it beside its timings, so that two
runs that print different tables can be told apart; `docs/reproducing.md` says how to pin it."""
from __future__ import annotations

import os

import cv2
import numpy as np
import pycolmap
import torch

# environment variables that cap a library's SIMD level or set torch's threads
KERNEL_VARIABLES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS",
                    "MKL_CBWR", "NPY_DISABLE_CPU_FEATURES", "OPENCV_CPU_DISABLE",
                    "OMP_NUM_THREADS")


def numpy_simd() -> str:
    """The highest SIMD target numpy dispatches to on this machine ("baseline" if none)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # a numpy without these (private) tables
        return "unknown"
    enabled = [t for t in __cpu_dispatch__ if __cpu_features__.get(t)]
    return enabled[-1] if enabled else "baseline"


def numeric_environment() -> dict[str, object]:
    """Versions, SIMD levels and threads of the libraries that compute a run, and the kernel
    variables that were set."""
    return {
        "torch": torch.__version__, "torch_cpu_kernels": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "numpy": np.__version__, "numpy_simd": numpy_simd(),
        "opencv": cv2.__version__, "opencv_cpu": cv2.getCPUFeaturesLine(),
        "pycolmap": pycolmap.__version__,
        "variables": {k: os.environ[k] for k in KERNEL_VARIABLES if k in os.environ},
    }


def summary() -> str:
    """One line: torch's and numpy's SIMD level, torch's threads and the kernel variables set."""
    env = numeric_environment()
    variables = " ".join(f"{k}={v}" for k, v in env["variables"].items())
    return (f"torch {env['torch']} {env['torch_cpu_kernels']}, {env['torch_threads']} threads; "
            f"numpy {env['numpy']} {env['numpy_simd']}" + (f"; {variables}" if variables else ""))


if __name__ == "__main__":
    print(summary())
