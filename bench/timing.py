"""How bench/speed.py measures: wall-clock seconds of one call (synchronised on a GPU), interleaved rounds,
medians of paired ratios with a percentile-bootstrap interval, FLOPs by dispatch, peak RSS (and GPU
memory), and the machine it all ran on."""

import os
import platform
import resource
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry


def timed(fn, repeats: int, device: str) -> float:
    fn()  # warm-up
    return median([once(fn, device) for _ in range(repeats)])


def once(fn, device: str) -> float:
    if device == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    fn()
    if device == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t


class FlopCount(TorchDispatchMode):
    """Counts the FLOPs of every op torch's flop formulas know (matmuls, convolutions, attention), forward
    and backward alike, by dispatch (FlopCounterMode's module hooks break on a no_grad block inside a graph).
    A MoE/dense FLOP ratio is where the time ratio goes as per-op costs vanish: with no overhead in either
    step, time follows arithmetic. Overhead in the dense step can put the time ratio below it."""

    def __init__(self):
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += formula(*args, **(kwargs or {}), out_val=out)
        return out


def flops(fn) -> int:
    with FlopCount() as count:
        fn()
    return count.total


def alternating(fns: dict, n: int, device: str, warmup: int = 0) -> dict:
    """warmup + n rounds of every fn once, the order reversed every other round (an order effect cancels)
    -> name: the n timed rounds' seconds, paired by index."""
    times = {name: [] for name in fns}
    for j in range(warmup + n):
        for name in list(fns)[:: 1 if j % 2 else -1]:
            s = once(fns[name], device)
            times[name] += [s] if j >= warmup else []
    return times


def median(times: list) -> float:
    return sorted(times)[len(times) // 2]


def paired(out: dict, key: str, ratios: list):
    """out[key]: the median of paired ratios; out[key_ci]: its 95% percentile-bootstrap interval (the sets
    resampled with replacement, 2000 times): this machine's noise, not a second measurement."""
    r = torch.tensor(ratios, dtype=torch.float64)
    resampled = r[torch.randint(len(r), (2000, len(r)), generator=torch.Generator().manual_seed(0))]
    medians = resampled.sort(dim=1).values[:, len(r) // 2]  # the upper median, as median()
    out[key], out[f"{key}_ci"] = median(ratios), [medians.quantile(q).item() for q in (0.025, 0.975)]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


def peak_gpu_mb() -> float:
    return torch.cuda.max_memory_allocated() / 2**20  # the most torch's CUDA allocator had handed out


def machine(device: str) -> str:
    """The CPU (model, cores, the ISA torch's kernels use, native bf16: it decides every bf16 ratio) or the
    card."""
    if device == "cuda":
        return (
            f"{torch.cuda.get_device_name()}, "
            f"{torch.cuda.get_device_properties(0).total_memory / 2**30:.0f} GiB"
        )
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    model = next(
        (line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")),
        platform.processor() or platform.machine(),
    )
    bf16 = "+".join(f for f in ("avx512_bf16", "amx_bf16") if f" {f}" in info) or "none"
    return (
        f"{model}, {os.cpu_count()} cores, torch CPU kernels {torch.backends.cpu.get_cpu_capability()}, "
        f"native bf16: {bf16}"
    )
