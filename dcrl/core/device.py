"""Where the learner computes and in what number format: the device a config's `device` stands for on this
machine, and the precision its `ddpg.precision` stands for there.

Torch is imported only inside the functions that ask it about the machine, so the config and its tools load
without it.
"""

from __future__ import annotations

import enum
import os
import re
from pathlib import Path

from dcrl.core.errors import ConfigError

DEVICE_PATTERN = re.compile(r"auto|cpu|cuda(:\d+)?")
"""What the `device` setting admits: auto, cpu, cuda, or cuda:N for GPU N."""


class Precision(enum.StrEnum):
    """The number format of the learner's matrix products; weights, Adam state, normalizers and losses stay fp32."""

    FP32 = "fp32"
    BF16 = "bf16"  # autocast to bfloat16: CPUs with avx512_bf16 or AMX, GPUs of compute capability 8 and up
    TF32 = "tf32"  # CUDA only: fp32 matmuls on TensorFloat-32 tensor cores
    AUTO = "auto"  # bf16 where the learner's device supports it, else fp32


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one, else every CPU)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def resolve_device(device: str) -> str:
    """The device that `auto` stands for on this machine (cuda when torch sees a GPU, else cpu); others as given."""
    if device != "auto":
        return device
    import torch  # here, not at the top: the launcher and the config tools need no torch until a learner does

    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_precision(precision: Precision, device: str) -> Precision:
    """The precision `precision` stands for on `device` of this machine; one the device lacks is a ConfigError.

    `auto` is bf16 where the device computes it natively, else fp32: a CPU without bf16 instructions would emulate
    it, slower than fp32.
    """
    precision = Precision(precision)
    if precision is Precision.FP32:
        return precision
    on_cuda = device.startswith("cuda")
    if precision is Precision.TF32:
        if not on_cuda:
            raise ConfigError(
                f"ddpg.precision = tf32 on device {device}; allowed there: fp32, bf16, auto (tf32 is CUDA's)"
            )
        return precision
    supported, where = _bf16_support(device)
    if precision is Precision.AUTO:
        return Precision.BF16 if supported else Precision.FP32
    if not supported:
        raise ConfigError(f"ddpg.precision = bf16, but {where}; allowed here: fp32 or auto")
    return precision


def _bf16_support(device: str) -> tuple[bool, str]:
    """Whether `device` computes bf16 matmuls natively, and where not, why not in words."""
    import torch

    if device.startswith("cuda"):
        index = int(device.partition(":")[2] or 0)
        if not torch.cuda.is_available() or index >= torch.cuda.device_count():
            return False, f"torch sees no GPU {device}"
        major, minor = torch.cuda.get_device_capability(index)
        if major < 8:
            return False, f"{device} has compute capability {major}.{minor}, bf16 needs 8.0 or more"
        return True, ""
    flags = cpu_flags()
    if flags & {"avx512_bf16", "amx_bf16"}:
        return True, ""
    return False, "this CPU has neither avx512_bf16 nor amx_bf16 (/proc/cpuinfo flags)"


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (Linux x86); empty where there is no such file."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return set()
