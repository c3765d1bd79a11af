"""Speed code, kept apart from the maths it speeds up: drop-ins with the same parameters and state dict,
each proven equal to the plain module by a test (tests/test_speed_paths.py, tests/test_maths.py).

    policy = fast.enable(policy)   # train.py, eval_libero.py, analysis/alignment.py, bench: on by default

- fused_lora.FusedLoRAMoEFFN replaces every lora_moe.LoRAMoEFFN: one full-width down matmul, hand-written
  backwards, the k = 1 deltas added in place when sampling.
- cpu_kernels.cpu_fast_paths on the frozen VLM: large gradient-free CPU linears on oneDNN, SigLIP's GELU
  fused into its fc1, SigLIP's bf16 attention as oneDNN bf16 products. Each applies only on a CPU, where
  no gradient flows, in the dtypes it names; anything else (a GPU, training the VLM) runs the plain path.
Without enable() the policy runs lora_moe.py and layers.py as written: the same numbers up to rounding.
"""

from fast.cpu_kernels import cpu_fast_paths
from fast.fused_lora import FusedLoRAMoEFFN
from lora_moe import LoRAMoEFFN


def enable(policy):
    """Swap the fast drop-ins into a VLAPolicy (or a backbone) in place; returns it."""
    for m in policy.modules():
        if type(m) is LoRAMoEFFN:
            m.__class__ = FusedLoRAMoEFFN
    backbone = getattr(policy, "backbone", policy)
    cpu_fast_paths(backbone.vlm)
    return policy
