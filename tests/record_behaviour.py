"""Record a policy's observable behaviour on fixed inputs, to compare before/after a refactor.

    python tests/record_behaviour.py OUT.pt            # record
    python tests/record_behaviour.py OUT.pt --compare BEFORE.pt   # record and print the max |diff|

For smolvla-tiny, dense and MoE (k = 1, 2, router_sees_action), with random non-zero LoRA B so the
experts matter: sampled actions, every Euler step's velocity, routing, and the losses. Public API only.
"""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import flow_matching as fm  # noqa: E402
from conftest import make_batch  # noqa: E402
from policy import VLAPolicy  # noqa: E402

CASES = {
    "dense": dict(num_experts=0),
    "moe_k1": dict(num_experts=4, top_k=1),
    "moe_k2": dict(num_experts=4, top_k=2),
    "moe_k2_sees_action": dict(num_experts=4, top_k=2, router_sees_action=True),
    "moe_k1_sees_action": dict(num_experts=4, top_k=1, router_sees_action=True),
}


def record() -> dict:
    torch.set_num_threads(1)
    batch = make_batch()
    g = torch.Generator().manual_seed(1)
    noise, time = torch.randn(2, 50, 32, generator=g), torch.rand(2, generator=g)
    out = {}
    for name, kw in CASES.items():
        policy = VLAPolicy.from_preset("smolvla-tiny", seed=0, **kw)
        gen = torch.Generator().manual_seed(2)
        with torch.no_grad():
            for n, p in policy.named_parameters():
                if ".lora_B_" in n:
                    p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
        velocities = []
        euler = fm.euler_sample

        def recording(velocity_fn, x, num_steps):
            return euler(
                lambda x_t, t: velocities.append(velocity_fn(x_t, t)) or velocities[-1], x, num_steps
            )

        fm.euler_sample = recording
        try:
            actions, routing = policy.sample_actions(batch, noise=noise)
        finally:
            fm.euler_sample = euler
        losses = policy(batch, noise, time)
        rec = {"actions": actions, "velocities": torch.stack(velocities)}
        rec.update({k: losses[k].detach() for k in ("fm_loss", "lb_loss", "z_loss", "loss", "per_element")})
        if routing is not None:
            rec.update(
                route_indices=routing.indices.float(),
                route_weights=routing.weights,
                train_probs=losses["routing"].probs.detach(),
            )
        out[name] = rec
    return out


def max_diff(a: dict, b: dict) -> float:
    worst = 0.0
    for case in a:
        for key in a[case]:
            d = (a[case][key].float() - b[case][key].float()).abs().max().item()
            print(f"{case:22s} {key:15s} max|diff| = {d:.3g}")
            worst = max(worst, d)
    return worst


if __name__ == "__main__":
    now = record()
    torch.save(now, sys.argv[1])
    if "--compare" in sys.argv:
        print("overall max |diff| =", max_diff(torch.load(sys.argv[sys.argv.index("--compare") + 1]), now))
