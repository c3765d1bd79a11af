"""Speed ratios, measured in one run on whatever machine runs this (never as timed tests).

    python bench.py                 # CPU: FFN and policy ratios at SmolVLA's expert sizes
    python bench.py --device=cuda   # the same on a GPU (bf16 autocast)

1. LoRA-MoE FFN vs the dense FFN at SmolVLA's expert size (720 -> 2048, r = 16, E = 16), forward +
   backward: the routed deltas should cost a few percent, not E times the FFN.
2. The policy's training step, MoE vs dense, on the smolvla-tiny preset.
3. Sampling with the prefix K/V cache (prefix once, 10 suffix passes) vs the prefix recomputed at
   every Euler step (what a cache-less implementation pays).
"""

import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass

import torch

import cli
from lora_moe import LoRAMoEFFN
from router import Routing
from policy import VLAPolicy


@dataclass
class BenchConfig:
    device: str = "cpu"  # cpu | cuda
    batch_size: int = 8  # samples per call
    repeats: int = 5  # timed repetitions (median reported)
    threads: int = 1  # CPU threads; 1 keeps ratios stable on a busy machine (a preempted thread stalls every op)


def timed(fn, repeats: int, device: str) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def main(argv):
    c = cli.parse(BenchConfig, argv, doc=__doc__)
    dev, B = c.device, c.batch_size
    torch.set_num_threads(c.threads)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if dev == "cuda" else nullcontext()
    torch.manual_seed(0)
    x = torch.randn(B, 50, 720, device=dev, requires_grad=True)
    idx = torch.randint(0, 16, (B, 1), device=dev)
    w = torch.ones(B, 1, device=dev)
    rows = []
    dense = LoRAMoEFFN(720, 2048, num_experts=0).to(dev)
    moe = LoRAMoEFFN(720, 2048, num_experts=16, rank=16).to(dev)
    moe.load_state_dict(dense.state_dict(), strict=False)

    def ffn_step(m, *args):
        with amp:
            m(x, *args).float().square().mean().backward()

    t_dense = timed(lambda: ffn_step(dense), c.repeats, dev)
    t_moe = timed(lambda: ffn_step(moe, Routing(idx, w)), c.repeats, dev)
    rows.append(("FFN fwd+bwd, 720->2048, E=16 r=16 k=1", t_dense, t_moe))
    idx2, w2 = torch.randint(0, 16, (B, 2), device=dev), torch.full((B, 2), 0.5, device=dev)
    rows.append(("FFN fwd+bwd, top-2", t_dense, timed(lambda: ffn_step(moe, Routing(idx2, w2)), c.repeats, dev)))

    batch = {"observation.images.image": torch.rand(B, 3, 64, 64), "observation.images.image2": torch.rand(B, 3, 64, 64),
             "observation.state": torch.randn(B, 8), "task": ["pick up the bowl"] * B,
             "action": torch.randn(B, 50, 7), "action_is_pad": torch.zeros(B, 50, dtype=torch.bool)}
    pd = VLAPolicy.from_preset("smolvla-tiny", num_experts=0).to(dev)
    pm = VLAPolicy.from_preset("smolvla-tiny", num_experts=16, top_k=1).to(dev)

    def train_step(p):
        with amp:
            p(batch)["loss"].backward()

    rows.append(("policy train step (smolvla-tiny)", timed(lambda: train_step(pd), c.repeats, dev),
                 timed(lambda: train_step(pm), c.repeats, dev)))

    def uncached():  # the prefix recomputed at every Euler step
        with torch.no_grad(), amp:
            inp = pm.prepare(batch)
            x_t = torch.randn(B, 50, 32, device=dev)
            for i in range(pm.config.num_steps):
                cache, pad, ctx = pm.encode(inp)
                suffix = pm.backbone.embed_suffix(x_t, torch.full((B,), 1 - i / 10, device=dev), inp["state"])
                x_t = x_t - 0.1 * pm.backbone.suffix_forward(suffix, cache, pad, pm.route(ctx, suffix)).float()

    def cached():
        with amp:
            pm.sample_actions(batch)

    rows.append(("sample_actions: cached prefix (B) vs recomputed (A)", timed(uncached, c.repeats, dev),
                 timed(cached, c.repeats, dev)))
    print(f"device {dev}, batch {B}, median of {c.repeats}, torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"| {'what':55s} | A (ms) | B (ms) | B / A |")
    print(f"|{'-' * 57}|--------|--------|-------|")
    for name, a, b in rows:
        name = name if "cached" in name else name + ": dense (A) vs MoE (B)"
        print(f"| {name:55s} | {1000 * a:6.1f} | {1000 * b:6.1f} | {b / a:5.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
