"""The fast paths compute what the reference paths compute: the frozen prefix without a graph, SDPA
attention, bf16 autocast on the CPU, the frozen VLM's linears and SigLIP's fused GELU on oneDNN, SigLIP's
bf16 attention as oneDNN bf16 products."""

import copy
import types

import pytest
import torch

from conftest import make_batch
from fast import cpu_kernels
from fast.cpu_kernels import OneDNNGeluMLP, OneDNNLinear, cpu_fast_paths
from layers import attend, attend_einsum, attention_mask
from test_model import fixed_noise_time, tiny


def trained_tiny(top_k=2):
    """A tiny MoE policy whose every weight moves the output (B = 0 would hide the LoRA paths)."""
    policy = tiny(num_experts=4, top_k=top_k)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if ".lora_B_" in name or name.startswith("router.mlp.2"):
                p.copy_(0.3 * torch.randn(p.shape, generator=g))
    return policy


def loss_grads_and_saved_bytes(policy, batch, noise, time):
    """The loss, every gradient, and the bytes autograd keeps for backward during the prefix pass."""
    saved, encode = [0], policy.encode

    def pack(t):
        saved[0] += t.numel() * t.element_size()
        return t

    def counted_encode(inputs):
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            return encode(inputs)

    policy.encode = counted_encode
    try:
        loss = policy(batch, noise, time)["loss"]
    finally:
        del policy.encode
    policy.zero_grad(set_to_none=True)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
    return loss.item(), grads, saved[0]


def test_frozen_prefix_without_graph_gives_the_same_loss_and_every_gradient():
    policy, batch = trained_tiny(), make_batch()  # two instructions of different lengths: padded language
    noise, time = fixed_noise_time()
    vlm = [p for n, p in policy.named_parameters() if n.startswith("backbone.vlm.")]
    for p in vlm:  # train.py's default --train=expert
        p.requires_grad_(False)
    loss, grads, saved = loss_grads_and_saved_bytes(policy, batch, noise, time)
    vlm[-1].requires_grad_(True)  # a trainable VLM weight: the whole prefix runs with its graph, as before
    ref_loss, ref_grads, ref_saved = loss_grads_and_saved_bytes(policy, batch, noise, time)
    assert loss == pytest.approx(ref_loss, rel=1e-6)
    trainable = {n for n, p in policy.named_parameters() if not n.startswith("backbone.vlm.")}
    assert (
        trainable <= set(grads) and "backbone.state_proj.weight" in grads and "router.mlp.0.weight" in grads
    )
    for name in trainable:
        torch.testing.assert_close(grads[name], ref_grads[name], atol=1e-6, rtol=1e-5, msg=name)
    assert grads["backbone.state_proj.weight"].abs().max() > 1e-4  # W_s gets its gradient through the VLM
    assert saved < 0.5 * ref_saved, (saved, ref_saved)  # only their K/V are kept, for the state query


def random_attention(B=2, L=23, H=6, Hkv=2, d=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(B, L, n, d, generator=g) for n in (H, Hkv, Hkv))
    pad = torch.ones(B, L, dtype=torch.bool)
    pad[1, 12:20] = False  # padding inside the sequence: fully masked query rows
    starts = torch.zeros(B, L, dtype=torch.bool)
    starts[:, -3:] = True  # causal tail
    return q, k, v, attention_mask(pad, starts)


def test_sdpa_attend_equals_the_einsum_reference_and_never_gives_nan():
    q, k, v, mask = random_attention()
    out, ref = attend(q, k, v, mask), attend_einsum(q, k, v, mask)
    assert out.shape == (2, 23, 6 * 16) and not out.isnan().any()
    torch.testing.assert_close(out, ref, atol=2e-6, rtol=0)  # padding rows included: uniform weights
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out16 = attend(q.bfloat16(), k.bfloat16(), v.bfloat16(), mask)
    assert out16.dtype == torch.bfloat16 and not out16.isnan().any()
    torch.testing.assert_close(out16.float(), ref, atol=3e-2, rtol=0)


@pytest.mark.parametrize("top_k", [1, 2])
def test_bf16_autocast_on_the_cpu_samples_and_trains_close_to_fp32(top_k):
    policy, batch = trained_tiny(top_k), make_batch()
    noise, _ = fixed_noise_time()
    a32, r32 = policy.sample_actions(batch, noise=noise)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a16, r16 = policy.sample_actions(batch, noise=noise)
    assert a16.dtype == torch.float32 and torch.isfinite(a16).all()
    err = (a16 - a32).abs().max().item()
    assert 0 < err < 0.05 * a32.abs().max().item(), err  # bf16 really ran, and stays close
    assert torch.equal(r16.indices, r32.indices)
    noise, time = fixed_noise_time()
    l32 = policy(batch, noise, time)["loss"]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        l16 = policy(batch, noise, time)["loss"]
    l16.backward()
    assert l16.item() == pytest.approx(l32.item(), rel=0.05)
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)


def test_bench_flop_count_is_the_matmul_arithmetic_of_the_lora_moe_ffn():
    """bench/speed.py's FLOP count: the MoE FFN's forward costs 2 (3 d F + 3 r (d + F)) per token at k = 1
    (base gate, up, down + one rank-r delta on each), the dense one 2 (3 d F); with the backward, 3x that."""
    from bench.timing import flops
    from fast.fused_lora import FusedLoRAMoEFFN
    from router import Routing

    B, T, d, F, r = 2, 5, 48, 256, 16
    x = torch.randn(B, T, d, requires_grad=True)
    dense, moe = FusedLoRAMoEFFN(d, F), FusedLoRAMoEFFN(d, F, num_experts=4, rank=r)
    routing = Routing(torch.tensor([[1], [3]]), torch.ones(B, 1, requires_grad=True))
    assert flops(lambda: dense(x)) == 2 * B * T * 3 * d * F
    assert flops(lambda: moe(x, routing)) == 2 * B * T * (3 * d * F + 3 * r * (d + F))
    assert flops(lambda: dense(x).sum().backward()) == 3 * flops(lambda: dense(x))


class OpNames(torch.utils._python_dispatch.TorchDispatchMode):
    """Records the name of every op that reaches the dispatcher."""

    def __init__(self):
        super().__init__()
        self.names = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.names.append(str(func))
        return func(*args, **(kwargs or {}))


def ran_ops(fn):
    """fn's result and the names of every op it dispatched, joined."""
    with OpNames() as ops:
        out = fn()
    return out, " ".join(ops.names)


def ran_onednn(fn):
    out, ops = ran_ops(fn)
    return out, "_linear_pointwise" in ops


@pytest.mark.skipif(not cpu_kernels.ONEDNN, reason="this torch has no oneDNN (mkldnn) CPU backend")
def test_onednn_linear_runs_only_without_a_gradient_and_equals_f_linear():
    torch.manual_seed(0)
    plain = torch.nn.Sequential(torch.nn.Linear(512, 256), torch.nn.ReLU(), torch.nn.Linear(256, 64))
    fast = cpu_fast_paths(
        torch.nn.Sequential(torch.nn.Linear(512, 256), torch.nn.ReLU(), torch.nn.Linear(256, 64))
    )
    fast.load_state_dict(plain.state_dict())  # the same keys
    assert isinstance(fast[0], OneDNNLinear) and not isinstance(fast[1], OneDNNLinear)
    x = torch.randn(4, 40, 512)  # 160 x 512 x 256 = 21M multiply-adds: above ONEDNN_MIN_MACS
    with torch.no_grad():
        out, used = ran_onednn(lambda: fast[0](x))
        assert used
        torch.testing.assert_close(out, plain[0](x), atol=1e-5, rtol=1e-5)
        assert not ran_onednn(lambda: fast[0](x[:, :2]))[1]  # 8 rows: too small, F.linear
        with torch.autocast("cpu", dtype=torch.bfloat16):  # autocast's own bf16 matmul
            out, used = ran_onednn(lambda: fast[0](x))
        assert out.dtype == torch.bfloat16 and not used
    out, used = ran_onednn(lambda: fast(x).square().sum())  # weights trainable: autograd's F.linear
    assert not used
    out.backward()
    plain(x).square().sum().backward()
    for (name, p), q in zip(fast.named_parameters(), plain.parameters()):
        torch.testing.assert_close(p.grad, q.grad, msg=name)
    fast.requires_grad_(False)  # frozen, but the input needs its gradient (the state token's pass)
    x.requires_grad_(True)
    out, used = ran_onednn(lambda: fast[0](x))
    assert out.requires_grad and not used


@pytest.mark.skipif(not cpu_kernels.ONEDNN, reason="this torch has no oneDNN (mkldnn) CPU backend")
def test_siglip_mlp_fuses_its_gelu_on_onednn_only_without_a_gradient_and_equals_transformers():
    from transformers.models.smolvlm.modeling_smolvlm import SmolVLMVisionConfig, SmolVLMVisionMLP

    cfg = SmolVLMVisionConfig(hidden_size=256, intermediate_size=512)  # SigLIP's gelu_pytorch_tanh
    torch.manual_seed(0)
    plain, fast = SmolVLMVisionMLP(cfg), cpu_fast_paths(SmolVLMVisionMLP(cfg))
    fast.load_state_dict(plain.state_dict())  # the same keys
    assert isinstance(fast, OneDNNGeluMLP)
    x = torch.randn(2, 100, 256)  # 200 x 256 x 512 = 26M multiply-adds: above ONEDNN_MIN_MACS
    with torch.no_grad():
        want = plain(x)
        out, used = ran_onednn(lambda: fast(x))
        assert used
        torch.testing.assert_close(out, want, atol=1e-5, rtol=1e-5)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out16, used = ran_onednn(lambda: fast(x))
            plain16 = plain(x)
            cpu_kernels.ONEDNN_BF16, available = (
                False,
                cpu_kernels.ONEDNN_BF16,
            )  # a CPU whose oneDNN has no bf16
            try:
                fallback, fallback_used = ran_onednn(lambda: fast(x))
            finally:
                cpu_kernels.ONEDNN_BF16 = available
        assert not fallback_used and torch.equal(fallback, plain16)  # autocast's linear, then the GELU
        assert used == cpu_kernels.ONEDNN_BF16 and out16.dtype == torch.bfloat16
        fused_err, plain_err = ((o.float() - want).abs().mean() for o in (out16, plain16))
        if used:
            assert (
                fused_err < plain_err
            )  # one rounding fewer than autocast's linear-then-GELU (~13% less here)
        torch.testing.assert_close(out16.float(), want, atol=0.05, rtol=0.02)
    out, used = ran_onednn(lambda: fast(x).square().sum())  # weights trainable: autograd's path
    assert not used
    out.backward()
    plain(x).square().sum().backward()
    for (name, p), q in zip(fast.named_parameters(), plain.parameters()):
        torch.testing.assert_close(p.grad, q.grad, msg=name)


@pytest.mark.skipif(not cpu_kernels.ONEDNN, reason="this torch has no oneDNN (mkldnn) CPU backend")
@pytest.mark.parametrize("logit_std", [1.0, 8.0])  # diffuse and sharp attention
def test_bf16_product_attention_blocks_heads_runs_only_where_it_should_and_stays_near_flash_error(
    monkeypatch, logit_std
):
    from transformers.integrations.sdpa_attention import sdpa_attention_forward

    monkeypatch.setattr(
        cpu_kernels, "BF16_PRODUCTS", True
    )  # the path runs on any CPU (slowly without AVX512-BF16)
    monkeypatch.setattr(
        cpu_kernels, "LOGITS_BLOCK", 3 * 64**2
    )  # 3 of the 2 x 4 heads per block: a partial last one
    torch.manual_seed(0)
    # transformers' layout, (B, H, L, d) views of (B, L, H, d); the logits 0.25 q.k have std logit_std
    q32, k32, v32 = (
        torch.randn(2, 64, 4, 16).mul(s).transpose(1, 2) for s in (logit_std**0.5, logit_std**0.5, 1)
    )
    want = torch.nn.functional.scaled_dot_product_attention(q32, k32, v32, scale=0.25).transpose(1, 2)
    q, k, v = (t.bfloat16() for t in (q32, k32, v32))  # as a bf16 model's projections round them
    attention = lambda module, *args: cpu_kernels.bf16_product_attention(
        module, *args, scaling=0.25, is_causal=False
    )[0]
    with torch.no_grad():
        out, ops = ran_ops(lambda: attention(None, q, k, v, None))
        assert (
            "baddbmm" in ops
            and "flash" not in ops
            and out.shape == (2, 64, 4, 16)
            and out.dtype == torch.bfloat16
        )
        sdpa = lambda module, *args: sdpa_attention_forward(module, *args, scaling=0.25, is_causal=False)[0]
        flash = sdpa(None, q, k, v, None)
        ours_err, flash_err = ((o.float() - want).abs().mean().item() for o in (out, flash))
        assert ours_err < 2.5 * flash_err, (
            ours_err,
            flash_err,
        )  # the bf16 logits: 1.3x (std 1), 1.6x (std 8)
        mask = torch.ones(2, 1, 64, 64, dtype=torch.bool)
        gqa = types.SimpleNamespace(
            num_key_value_groups=2
        )  # 2 K/V heads for 4 query heads, as transformers' modules
        for module, args in (
            (None, (q.float(), k.float(), v.float(), None)),
            (None, (q, k, v, mask)),
            (gqa, (q, k[:, :2], v[:, :2], None)),
        ):  # fp32, a mask, GQA: SDPA, exactly
            assert torch.equal(attention(module, *args), sdpa(module, *args))
        monkeypatch.setattr(cpu_kernels, "BF16_PRODUCTS", False)  # a CPU without native bf16, or with AMX
        assert torch.equal(attention(None, q, k, v, None), flash)
    monkeypatch.setattr(cpu_kernels, "BF16_PRODUCTS", True)
    q.requires_grad_(True)  # a gradient through it: SDPA's autograd
    assert torch.equal(attention(None, q, k, v, None).detach(), flash)


@pytest.mark.skipif(not cpu_kernels.ONEDNN, reason="this torch has no oneDNN (mkldnn) CPU backend")
def test_cpu_fast_paths_put_siglip_on_bf16_product_attention_and_its_output_stays_near_sdpa(monkeypatch):
    from transformers.models.smolvlm.modeling_smolvlm import SmolVLMVisionConfig, SmolVLMVisionTransformer

    monkeypatch.setattr(cpu_kernels, "BF16_PRODUCTS", True)
    cfg = SmolVLMVisionConfig(
        hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4
    )
    torch.manual_seed(0)
    plain = SmolVLMVisionTransformer._from_config(cfg).encoder
    fast = SmolVLMVisionTransformer._from_config(
        copy.deepcopy(cfg)
    ).encoder  # its own config, as each backbone's
    fast.load_state_dict(plain.state_dict())
    cpu_fast_paths(fast)
    assert fast.config._attn_implementation == "bf16_products" and plain.config._attn_implementation == "sdpa"
    x = torch.randn(2, 256, 64)
    with torch.no_grad():
        want = plain(inputs_embeds=x).last_hidden_state
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out, ops = ran_ops(lambda: fast(inputs_embeds=x).last_hidden_state)
            ref16 = plain(inputs_embeds=x).last_hidden_state
    assert "baddbmm" in ops and "flash" not in ops
    ours_err, sdpa_err = ((o.float() - want).abs().mean().item() for o in (out, ref16))
    assert ours_err < 1.5 * sdpa_err, (
        ours_err,
        sdpa_err,
    )  # the whole encoder in bf16: other roundings dominate
