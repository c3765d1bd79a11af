"""Record lerobot 0.3.2's PI0Policy on a fixed batch, for tests/test_pi0.py (runs in the lerobot venv).

    python build_tiny_pi0.py --out DIR && python make_reference_pi0.py --dir DIR

writes DIR/ref.safetensors. lerobot 0.3.2 casts activations to bf16 inside its forward
(`.to(dtype=torch.bfloat16)` in embed_prefix/embed_suffix and every layer); its two modules see a `torch`
whose `bfloat16` is float32 here, so the reference is fp32 end to end (weights included) and parity can be
checked near 1e-5. The same batch through lerobot's unpatched bf16 path gives `bf16.*` (actions, loss) and its
per-step velocity error in the metadata: what precision alone moves. Tensor names:
  in.*      the raw batch (camera 2 non-square: resize-with-pad pads it) + explicit noise / time
  pre.*     lerobot's model inputs: ids, masks, images after resize-with-pad and x*2-1, padded state/action
  prefix.*  embed_prefix (embs, pad, flags), its 2-D mask and positions, final normed states, K/V per layer
  suffix.*  embed_suffix at the training time, the joint [prefix; suffix] 2-D mask and positions
  sample.*  per Euler step time, v_t; final x (normalised, 32 dims); the chunk (B, 50, 7) in env units
  train.*   training forward with the same noise/time: v_t, per-element losses (B, 50, 32), the scalar loss
  check.*   lerobot's joint pass at t = 1 vs its first cached Euler step (the two-pass design is exact)
"""

import argparse
import json
from pathlib import Path

import tv_shim  # noqa: F401  (must precede lerobot/transformers)
import torch
import transformers
from safetensors.torch import save_file

import lerobot
from build_tiny_pi0 import pi0_lerobot_patches

TASKS = ["pick up the black bowl and place it on the plate", "open the drawer"]
PAD_AFTER = 30  # sample 1's action chunk is padded from this step on


class Fp32Torch:
    """`torch`, except that torch.bfloat16 is float32: lerobot's hard-coded casts become no-ops."""

    def __getattr__(self, name):
        return torch.float32 if name == "bfloat16" else getattr(torch, name)


def make_batch(seed: int, chunk: int, max_action_dim: int):
    g = torch.Generator().manual_seed(seed)
    b = len(TASKS)
    batch = {
        "observation.images.image": torch.rand(b, 3, 40, 40, generator=g),  # small: stored in the fixture
        "observation.images.image2": torch.rand(
            b, 3, 30, 40, generator=g
        ),  # H x W: resized to 24 x 32, padded
        "observation.state": torch.randn(b, 8, generator=g),
        "action": torch.randn(b, chunk, 7, generator=g),
        "task": list(TASKS),
    }
    batch["action_is_pad"] = torch.zeros(b, chunk, dtype=torch.bool)
    batch["action_is_pad"][1, PAD_AFTER:] = True
    noise = torch.randn(b, chunk, max_action_dim, generator=g)
    time = torch.tensor([0.83, 0.27])  # explicit flow times, one per sample
    return batch, noise, time


def run(policy, batch, noise, time, full: bool) -> dict:
    from lerobot.policies.pi0.modeling_pi0 import make_att_2d_masks

    model, out = policy.model, {}
    nb = policy.normalize_targets(policy.normalize_inputs(dict(batch)))
    images, img_masks = policy.prepare_images(nb)
    state, actions = policy.prepare_state(nb), policy.prepare_action(nb)
    lang_tokens, lang_masks = policy.prepare_language(nb)
    if full:
        out.update(
            {
                "pre.lang_tokens": lang_tokens,
                "pre.lang_masks": lang_masks,
                "pre.state_padded": state,
                "pre.action_padded": actions,
                "pre.image0": images[0],
                "pre.image1": images[1],
            }
        )
        embs, pad, att = model.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        att2d, pos = make_att_2d_masks(pad, att), torch.cumsum(pad, dim=1) - 1
        (final, _), kv = model.paligemma_with_expert.forward(
            attention_mask=att2d,
            position_ids=pos,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
            fill_kv_cache=True,
        )
        out.update(
            {
                "prefix.embs": embs,
                "prefix.pad_masks": pad,
                "prefix.att_masks": att,
                "prefix.att_2d_masks": att2d,
                "prefix.position_ids": pos,
                "prefix.out": final,
            }
        )
        for i, d in kv.items():
            out[f"prefix.kv.{i}.key"], out[f"prefix.kv.{i}.value"] = d["key_states"], d["value_states"]
        t3 = time[:, None, None]
        s_embs, s_pad, s_att = model.embed_suffix(state, t3 * noise + (1 - t3) * actions, time)
        j_pad, j_att = torch.cat([pad, s_pad], 1), torch.cat([att, s_att.bool()], 1)
        out.update(
            {
                "suffix.embs": s_embs,
                "suffix.att_masks": s_att,
                "suffix.att_2d_masks": make_att_2d_masks(j_pad, j_att),
                "suffix.position_ids": torch.cumsum(j_pad, dim=1) - 1,
            }
        )

    steps, orig = [], model.denoise_step  # wrap denoise_step to see every Euler step

    def recording_step(state, prefix_pad_masks, past_key_values, x_t, timestep):
        v = orig(state, prefix_pad_masks, past_key_values, x_t, timestep)
        steps.append((x_t.clone(), timestep.clone(), v.clone()))
        return v

    model.denoise_step = recording_step
    policy.reset()
    first = policy.select_action(dict(batch), noise=noise.clone())  # sample_actions overwrites its noise
    chunk = torch.stack([first, *policy._action_queue], dim=1)  # (B, 50, 7): the whole queued chunk
    model.denoise_step = orig
    out["sample.time"] = torch.stack([s[1] for s in steps], 1)  # (B, S)
    out["sample.v_t"] = torch.stack([s[2] for s in steps], 1)  # (B, S, 50, 32)
    out["sample.x_final"] = steps[-1][0] - steps[-1][2] / len(steps)
    out["sample.actions"] = chunk

    captured = {}
    hook = model.action_out_proj.register_forward_hook(lambda m, i, o: captured.__setitem__("v", o.clone()))
    loss, loss_dict = policy.forward(dict(batch), noise=noise.clone(), time=time.clone())
    out["train.v_t"] = captured["v"]
    out["train.losses"] = loss_dict["losses_after_forward"]  # (B, 50, 32), before lerobot's pad masking
    out["train.loss"] = loss.detach().reshape(())
    if full:  # the joint pass at t = 1 on x_t = noise equals the first cached Euler step
        model.forward(
            images,
            img_masks,
            lang_tokens,
            lang_masks,
            state,
            actions,
            noise=noise.clone(),
            time=torch.ones(len(TASKS)),
        )
        out["check.v_joint_t1"] = captured["v"]
    hook.remove()
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dir", default="tiny_pi0")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    d = Path(args.dir)
    torch.set_num_threads(1)
    sizes = json.loads((d / "sizes.json").read_text())
    pi0_lerobot_patches(str(d / "tokenizer"), sizes["paligemma"]["text_config"]["vocab_size"])
    from lerobot.policies.pi0 import modeling_pi0, paligemma_with_expert
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    out = {}
    with torch.no_grad():
        bf16 = PI0Policy.from_pretrained(str(d / "ckpt")).eval()  # lerobot's own precision
        batch, noise, time = make_batch(args.seed, bf16.config.chunk_size, bf16.config.max_action_dim)
        ref_bf16 = run(bf16, batch, noise, time, full=False)
        for mod in (modeling_pi0, paligemma_with_expert):
            mod.torch = Fp32Torch()
        policy = PI0Policy.from_pretrained(str(d / "ckpt")).eval()
        assert all(v.dtype == torch.float32 for v in policy.state_dict().values() if v.is_floating_point())
        out.update(run(policy, batch, noise, time, full=True))
    out.update({f"in.{k}": v for k, v in batch.items() if k != "task"})
    out["in.noise"], out["in.time"] = noise, time
    out["bf16.sample.actions"], out["bf16.train.loss"] = ref_bf16["sample.actions"], ref_bf16["train.loss"]
    bf16_v = (ref_bf16["sample.v_t"] - out["sample.v_t"]).abs().amax(dim=(0, 2, 3))  # per Euler step
    diff = (out["check.v_joint_t1"] - out["sample.v_t"][:, 0]).abs().max().item()
    bf16_err = (out["bf16.sample.actions"] - out["sample.actions"]).abs().max().item()
    meta = {
        "tasks": json.dumps(TASKS),
        "seed": str(args.seed),
        "pad_after": str(PAD_AFTER),
        "sizes": json.dumps(sizes),
        "lerobot": lerobot.__version__,
        "transformers": transformers.__version__,
        "torch": torch.__version__,
        "num_euler_steps": str(out["sample.v_t"].shape[1]),
        "check_joint_vs_cached_max_abs": f"{diff:.3e}",
        "bf16_vs_fp32_actions_max_abs": f"{bf16_err:.3e}",
        "bf16_vs_fp32_velocity_max_abs_per_step": json.dumps([float(f"{x:.3e}") for x in bf16_v]),
    }
    save_file({k: v.detach().contiguous() for k, v in out.items()}, d / "ref.safetensors", metadata=meta)
    print(json.dumps({k: v for k, v in meta.items() if k != "sizes"}, indent=1))
    for k, v in out.items():
        extra = f" std={v.float().std().item():.3g}" if v.is_floating_point() and v.numel() > 1 else ""
        print(f"{k:34s} {str(tuple(v.shape)):20s} {str(v.dtype).replace('torch.', ''):8s}{extra}")


if __name__ == "__main__":
    main()
