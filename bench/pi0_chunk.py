"""pi0 at the published sizes on this CPU: seconds per action chunk (prefix + 10 Euler steps), bf16, random
weights (6.5 GB; no download). pi0 is GPU-only in practice; this says how far a CPU is from it.

    python -m bench.pi0_chunk                # 2 threads, batch 1
    python -m bench.pi0_chunk --threads=1 --batch=2
"""

import sys
import time
from dataclasses import dataclass

import torch

import cli
from pi0 import published_on_meta


@dataclass
class Pi0ChunkConfig:
    threads: int = 2  # CPU torch threads
    batch: int = 1  # chunks sampled at once


@torch.inference_mode()
def time_published_size(threads: int = 2, batch: int = 1):
    """Seconds per action chunk (prefix + 10 Euler steps) at the published size on CPU, bf16, random
    weights."""
    torch.set_num_threads(threads)
    bb = published_on_meta().to(torch.bfloat16).to_empty(device="cpu").eval()  # 6.5 GB
    for name, p in bb.named_parameters():  # norms at (1 + 0), the rest std 0.02
        p.zero_() if "norm" in name else p.normal_(0.0, 0.02)
    # a non-persistent buffer to_empty left blank
    pos = bb.vlm.vision_tower.vision_model.embeddings.position_ids
    pos.copy_(torch.arange(pos.shape[1])[None])
    cfg = bb.cfg
    images = [torch.rand(batch, 3, 224, 224) * 2 - 1 for _ in range(2)]
    tokens = torch.randint(0, 257152, (batch, cfg.tokenizer_max_length))
    state = torch.zeros(batch, cfg.max_state_dim, dtype=torch.bfloat16)
    t0, c0 = time.perf_counter(), time.process_time()
    cache, pad, _ = bb.prefix_forward(
        bb.embed_prefix(images, tokens, torch.ones_like(tokens, dtype=torch.bool), state)
    )
    t1 = time.perf_counter()
    x = torch.randn(batch, cfg.chunk_size, cfg.max_action_dim, dtype=torch.bfloat16)
    for step in range(cfg.num_steps):
        t = torch.full((batch,), 1.0 - step / cfg.num_steps)
        x = x - bb.suffix_forward(bb.embed_suffix(x, t, state), cache, pad) / cfg.num_steps
    t2, c2 = time.perf_counter(), time.process_time()
    print(
        f"batch {batch}, {threads} threads, bf16: prefix {t1 - t0:.1f} s, 10 Euler steps {t2 - t1:.1f} s, "
        f"chunk {t2 - t0:.1f} s wall / {c2 - c0:.1f} s CPU (torch {torch.__version__})"
    )


if __name__ == "__main__":
    cfg = cli.parse(Pi0ChunkConfig, sys.argv[1:], doc=__doc__)
    time_published_size(cfg.threads, cfg.batch)
