"""The small pieces pinned by hand: flow matching, router, balancing loss, LoRA deltas."""

import math

import pytest
import torch
import torch.nn.functional as F

import flow_matching as fm
from fast.fused_lora import FusedLoRAMoEFFN
from lora_moe import PROJECTIONS, LoRAMoEFFN
from router import Router, Routing, apply_override, load_balancing_loss, routing_stats, z_loss
from pi0 import gelu_tanh


def test_euler_is_exact_on_constant_velocity():
    noise = torch.randn(3, 50, 32)
    target = torch.randn(3, 50, 32)
    u = noise - target  # the straight path's constant velocity
    out = fm.euler_sample(lambda x, t: u, noise, num_steps=7)
    torch.testing.assert_close(out, target, atol=1e-5, rtol=0)


def test_euler_sees_times_from_one_down():
    seen = []
    fm.euler_sample(lambda x, t: (seen.append(t[0].item()), torch.zeros_like(x))[1], torch.zeros(1, 2, 2), 4)
    assert seen == pytest.approx([1.0, 0.75, 0.5, 0.25])


def test_time_distribution_and_path():
    t = fm.sample_time(200_000, generator=torch.Generator().manual_seed(0))
    assert t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1) has mean 1.5 / 2.5 = 0.6; scaled: 0.6 * 0.999 + 0.001
    assert t.mean().item() == pytest.approx(0.6 * 0.999 + 0.001, abs=3e-3)
    a, n = torch.randn(2, 5, 3), torch.randn(2, 5, 3)
    ones, zeros = torch.ones(2), torch.zeros(2)
    torch.testing.assert_close(fm.interpolate(a, n, ones), n)  # t = 1 is noise
    torch.testing.assert_close(fm.interpolate(a, n, zeros), a)  # t = 0 is data
    torch.testing.assert_close(fm.velocity_target(a, n), n - a)


def test_masked_mse_ignores_invalid_entries():
    pred, target = torch.zeros(1, 4, 2), torch.zeros(1, 4, 2)
    pred[0, 3] = 100.0  # a padded step with a huge error
    pred[0, 0, 0] = 2.0
    valid = torch.tensor([True, True, True, False])[None, :, None]
    assert fm.masked_mse(pred, target, valid).item() == pytest.approx(4.0 / 6.0)


def make_routing(probs, k):
    probs = torch.tensor(probs)
    top_p, idx = probs.topk(k, dim=-1)
    return Routing(idx, top_p / top_p.sum(-1, keepdim=True), probs, probs.log())


def test_balancing_loss_hand_computed_and_extremes():
    # 2 samples, 2 experts, top-1: picks [0, 0] -> f = [1, 0]; P = [(0.9 + 0.6)/2, (0.1 + 0.4)/2]
    r = make_routing([[0.9, 0.1], [0.6, 0.4]], k=1)
    assert load_balancing_loss(r).item() == pytest.approx(2 * (1.0 * 0.75 + 0.0 * 0.25))
    E = 4
    uniform = make_routing([[0.25] * 4] * 4, k=1)
    uniform = uniform._replace(indices=torch.arange(4)[:, None])  # each expert picked once
    assert load_balancing_loss(uniform).item() == pytest.approx(1.0)
    collapsed = make_routing([[1.0, 0, 0, 0]] * 4, k=1)
    assert load_balancing_loss(collapsed).item() == pytest.approx(E)
    # our convention divides f by k: uniform top-2 is 1 too, not k
    u2 = Routing(
        torch.tensor([[0, 1], [2, 3]]), torch.full((2, 2), 0.5), torch.full((2, 4), 0.25), torch.zeros(2, 4)
    )
    assert load_balancing_loss(u2).item() == pytest.approx(1.0)


def test_balancing_loss_gradient_pushes_toward_uniform():
    logits = torch.tensor([[2.0, 0.0], [2.0, 0.0]], requires_grad=True)
    probs = logits.softmax(-1)
    r = Routing(torch.zeros(2, 1, dtype=torch.long), torch.ones(2, 1), probs, logits)
    load_balancing_loss(r).backward()
    assert logits.grad[0, 0] > 0 > logits.grad[0, 1]  # descending lowers the overused expert
    # by hand: f = [1, 0], L = E * mean_b p_0(b), dp_0/dlogits = p_0 ([1, 0] - p): E/B * p_0 * [p_1, -p_1]
    p0 = torch.sigmoid(torch.tensor(2.0)).item()
    want = torch.tensor([[p0 * (1 - p0), -p0 * (1 - p0)]] * 2)
    torch.testing.assert_close(logits.grad, want, atol=1e-6, rtol=1e-6)


def test_topk_and_renormalised_weights():
    torch.manual_seed(0)
    router = Router(context_dim=6, num_experts=5, top_k=2)
    torch.nn.init.normal_(router.mlp[2].weight, std=1.0)
    r = router(torch.randn(7, 6))
    assert r.indices.shape == (7, 2) and r.weights.shape == (7, 2)
    torch.testing.assert_close(r.weights.sum(-1), torch.ones(7))
    assert torch.equal(r.indices, r.probs.topk(2, dim=-1).indices)
    assert (r.weights[:, 0] >= r.weights[:, 1]).all()
    r1 = Router(context_dim=6, num_experts=5, top_k=1)(torch.randn(7, 6))
    torch.testing.assert_close(r1.weights, torch.ones(7, 1))  # renormalised top-1 weight is 1 exactly


def test_top1_straight_through_weight_is_one_bit_for_bit():
    """The top-1 weight equals a forced expert's 1.0 exactly (not 1 - 2^-24): forcing the router's own pick
    repeats the free rollout bit for bit. Its gradient is still dp_e/dlogits."""
    torch.manual_seed(0)
    router = Router(context_dim=6, num_experts=4, top_k=1)
    torch.nn.init.normal_(router.mlp[2].weight, std=3.0)  # spread-out probabilities
    r = router(torch.randn(4096, 6))
    assert torch.equal(r.weights, torch.ones(4096, 1))
    logits = torch.randn(3, 4, requires_grad=True)
    p = logits.softmax(-1)
    top = p.topk(1, dim=-1).values
    (top - top.detach() + 1.0).sum().backward()
    want = torch.autograd.grad(logits.softmax(-1).topk(1, dim=-1).values.sum(), logits)[0]
    torch.testing.assert_close(logits.grad, want)


def test_z_loss_hand_computed():
    # logsumexp([0, ln 3]) = ln 4; logsumexp([ln 2, ln 2, ln 4]) = ln 8; mean of the squares
    logits = torch.tensor([[0.0, math.log(3.0), -math.inf], [math.log(2.0), math.log(2.0), math.log(4.0)]])
    r = Routing(torch.zeros(2, 1, dtype=torch.long), torch.ones(2, 1), logits.softmax(-1), logits)
    assert z_loss(r).item() == pytest.approx((math.log(4.0) ** 2 + math.log(8.0) ** 2) / 2, rel=1e-6)
    # shifting every logit by c shifts logsumexp by c: the loss sees the scale the softmax ignores
    shifted = r._replace(logits=logits + 1.0)
    assert z_loss(shifted).item() == pytest.approx(
        ((math.log(4.0) + 1) ** 2 + (math.log(8.0) + 1) ** 2) / 2, rel=1e-6
    )


def test_manual_override_only_touches_forced_samples():
    idx, w = torch.tensor([[1, 2], [3, 0], [4, 1]]), torch.tensor([[0.6, 0.4], [0.7, 0.3], [0.5, 0.5]])
    i2, w2 = apply_override(idx, w, torch.tensor([-1, 2, -1]), num_experts=5)
    assert torch.equal(i2, torch.tensor([[1, 2], [2, 2], [4, 1]]))
    assert torch.equal(w2[1], torch.tensor([1.0, 0.0])) and torch.equal(w2[0], w[0])
    with pytest.raises(ValueError, match="force_expert"):
        apply_override(idx, w, 5, num_experts=5)
    assert routing_stats(torch.tensor([0, 0, 1, 0]), 4) == pytest.approx(
        {
            "experts_used": 2,
            "route_entropy": -(0.75 * math.log(0.75) + 0.25 * math.log(0.25)),
            "max_share": 0.75,
        }
    )


def naive_expert_ffn(ffn, x, e, activation=F.silu):
    """FFN_e(x) with merged weights W + (alpha/r) B_e A_e: the definition, computed the slow way."""
    W = {}
    for name in ("gate", "up", "down"):
        W[name] = getattr(ffn, f"{name}_proj").weight
        if name in ffn.targets:
            W[name] = (
                W[name] + ffn.scale * getattr(ffn, f"lora_B_{name}")[e] @ getattr(ffn, f"lora_A_{name}")[e]
            )
    return F.linear(activation(F.linear(x, W["gate"])) * F.linear(x, W["up"]), W["down"])


@pytest.mark.parametrize("cls", [LoRAMoEFFN, FusedLoRAMoEFFN])  # the maths as written, and fast/'s drop-in
def test_lora_shapes_scale_and_equation_one(cls):
    torch.manual_seed(0)
    ffn = cls(hidden=12, intermediate=20, num_experts=3, rank=4, alpha=8.0)
    assert ffn.scale == 2.0  # alpha / r
    assert ffn.lora_A_gate.shape == (3, 4, 12) and ffn.lora_B_gate.shape == (3, 20, 4)
    assert ffn.lora_A_down.shape == (3, 4, 20) and ffn.lora_B_down.shape == (3, 12, 4)
    x = torch.randn(2, 5, 12)
    base = ffn(x)  # dense path
    idx, w = torch.tensor([[1], [2]]), torch.ones(2, 1)
    torch.testing.assert_close(ffn(x, Routing(idx, w)), base)  # B = 0: experts are the base exactly
    for p in (ffn.lora_B_gate, ffn.lora_B_up, ffn.lora_B_down):
        torch.nn.init.normal_(p, std=0.5)
    out1 = ffn(x, Routing(idx, w))
    torch.testing.assert_close(out1[0], naive_expert_ffn(ffn, x[0], 1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out1[1], naive_expert_ffn(ffn, x[1], 2), atol=1e-5, rtol=1e-5)
    # top-2, eq. (1): base + sum_e w_e (FFN_e - base)
    idx2, w2 = torch.tensor([[0, 2], [1, 0]]), torch.tensor([[0.7, 0.3], [0.4, 0.6]])
    out2 = ffn(x, Routing(idx2, w2))
    for b in range(2):
        want = base[b] + sum(w2[b, j] * (naive_expert_ffn(ffn, x[b], idx2[b, j]) - base[b]) for j in range(2))
        torch.testing.assert_close(out2[b], want, atol=1e-5, rtol=1e-5)
    with (
        torch.no_grad()
    ):  # sampling (no graph, no autograd nodes, deltas added in place): the same values, exactly
        assert torch.equal(ffn(x, Routing(idx, w)), out1) and torch.equal(ffn(x, Routing(idx2, w2)), out2)
    ffn.targets = (
        "up",
        "down",
    )  # k = 1 without gate (fused: TopOneHidden is skipped, eq. (1) through adapted())
    out3 = ffn(x, Routing(idx, w))
    with torch.no_grad():
        assert torch.equal(ffn(x, Routing(idx, w)), out3)


@pytest.mark.parametrize(
    "top_k,activation,targets",
    [
        (1, F.silu, PROJECTIONS),
        (1, gelu_tanh, PROJECTIONS),  # pi0's GeGLU: fast/fused_lora.py's closed-form backward
        (2, F.silu, PROJECTIONS),
        (1, F.silu, ("up", "down")),
    ],
)  # the last: k = 1 without TopOneHidden (eq. (1) as written)
def test_moe_gradients_are_equation_one(top_k, activation, targets):
    """lora_moe.py (eq. (1) as written) and fast/fused_lora.py's hand-written backwards (TopOneHidden at k =
    1, which skips h_0; LoRADelta), each against autograd through eq. (1) by definition with merged weights:
    the loss and every gradient, the router's (through its weights) included."""
    torch.manual_seed(0)
    ffn = LoRAMoEFFN(
        hidden=12, intermediate=20, num_experts=3, rank=4, alpha=8.0, targets=targets, activation=activation
    )
    for name in targets:
        torch.nn.init.normal_(getattr(ffn, f"lora_B_{name}"), std=0.5)
    x, target = torch.randn(2, 5, 12), torch.randn(2, 5, 12)
    idx = torch.tensor([[1, 0], [2, 1]])[:, :top_k]
    grads = []
    for variant in (FusedLoRAMoEFFN, LoRAMoEFFN, None):  # None: the definition
        ffn.__class__ = variant or LoRAMoEFFN
        xg, logits = x.clone().requires_grad_(), torch.tensor([[0.3, -0.2], [0.8, 0.1]], requires_grad=True)
        prob = logits[:, :top_k].softmax(dim=-1) if top_k > 1 else logits[:, :1].sigmoid()
        w = prob if top_k > 1 else 1.0 + prob - prob.detach()  # router.py's weights (top-1: straight-through)
        if variant is not None:
            y = ffn(xg, Routing(idx, w))
        else:  # eq. (1) by definition: base + sum_e w_e (FFN_e - base), h_0 and all
            base = ffn(xg)
            y = torch.stack(
                [
                    base[b]
                    + sum(
                        w[b, j] * (naive_expert_ffn(ffn, xg[b], idx[b, j], activation) - base[b])
                        for j in range(top_k)
                    )
                    for b in range(2)
                ]
            )
        loss = (y - target).square().mean()
        grads.append([loss] + list(torch.autograd.grad(loss, [xg, logits] + list(ffn.parameters()))))
    assert grads[0][2].abs().sum(dim=1).min() > 0  # the router's gradient is there, on each sample
    for fused, plain, definition in zip(*grads):
        torch.testing.assert_close(fused, definition, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(plain, definition, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("cls", [LoRAMoEFFN, FusedLoRAMoEFFN])
@pytest.mark.parametrize("top_k", [1, 2])
def test_router_gradient_is_exactly_zero_at_init(top_k, cls):
    """B = 0: every expert is the base FFN, so eq. (1) gives dL/dw = 0 exactly; rounding noise here would
    become lr-sized router steps under Adam (it did, when h_e - h_0 was one fused multiply-add)."""
    torch.manual_seed(0)
    ffn = cls(hidden=48, intermediate=256, num_experts=4, rank=16)
    w = torch.full((3, top_k), 1.0 / top_k, requires_grad=True)
    ffn(
        torch.randn(3, 50, 48), Routing(torch.tensor([[0, 1], [2, 3], [1, 0]])[:, :top_k], w)
    ).square().sum().backward()
    assert torch.equal(w.grad, torch.zeros_like(w))


def test_lora_targets_are_configurable_and_dense_has_no_extras():
    ffn = LoRAMoEFFN(hidden=8, intermediate=16, num_experts=2, rank=2, targets=("down",))
    names = {n for n, _ in ffn.named_parameters()}
    assert names == {"gate_proj.weight", "up_proj.weight", "down_proj.weight", "lora_A_down", "lora_B_down"}
    dense = LoRAMoEFFN(hidden=8, intermediate=16, num_experts=0)
    assert {n for n, _ in dense.named_parameters()} == {
        "gate_proj.weight",
        "up_proj.weight",
        "down_proj.weight",
    }
    with pytest.raises(ValueError, match="unknown LoRA targets"):
        LoRAMoEFFN(hidden=8, intermediate=16, num_experts=2, targets=("q",))
