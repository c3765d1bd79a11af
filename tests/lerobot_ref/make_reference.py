"""Record a numerical reference from lerobot 0.3.2's SmolVLA for parity tests (runs in the lerobot venv).

    python make_reference.py --ckpt tiny_smolvla_ckpt --out parity_ref.safetensors --seed 0

Everything is fp32 on CPU. Tensor names in the output file:
  in.*      the raw input batch (state, action, action_is_pad) + explicit noise/time; each camera as
            `in.<key>.low`, a uint8 (B, 3, H/16, W/16) grid that expand_image() upsamples (bilinear)
            to the (B, 3, H, W) image in [0, 1] lerobot saw: small to store, smooth but varying at
            every pixel, so the resize is exercised
  pre.*     what lerobot fed the model: normalised state/action (padded to 32), images after
            resize-with-pad and x*2-1, language ids / mask
  prefix.*  embed_prefix output (embs, pad/att masks), prefix pass output after the final VLM norm,
            per-layer K (after RoPE) / V cache
  sample.*  per Euler step: x_t (input), time, v_t; the final x (normalised, 32 dims) and the
            un-normalised actions (B,50,7) from predict_action_chunk; select_action's first action
  train.*   training forward with the same noise/time: x_t, u_t, v_t, per-element losses (B,50,32),
            lerobot's scalar loss, plus derived (not lerobot) masked losses
  check.*   lerobot self-consistency: joint-pass v at t=1 vs the cached-prefix first Euler step
The task strings, seed and versions are in the file's metadata ("tasks" is JSON).
"""

import argparse
import json

import tv_shim  # noqa: F401  (must precede lerobot/transformers)
import torch
import transformers
from safetensors.torch import save_file

import lerobot
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy, make_att_2d_masks

TASKS = ["pick up the black bowl and place it on the plate", "open the drawer"]
PAD_AFTER = 30  # sample 1's action chunk is padded from this step on


IMAGE_GRID = 16  # camera images are upsampled from a grid 16 times coarser
# what --fixture keeps (tests/fixtures/smolvla_lerobot): what tests/test_parity_lerobot.py compares;
# a name ending in "." keeps every tensor under it
FIXTURE_KEYS = (
    "in.",
    "pre.lang_tokens",
    "pre.lang_masks",
    "pre.state_padded",
    "prefix.embs",
    "prefix.pad_masks",
    "prefix.kv.",
    "sample.time",
    "sample.v_t",
    "sample.actions",
    "train.v_t",
    "train.loss",
    "train.derived.",
)


def in_fixture(key: str) -> bool:
    return key in FIXTURE_KEYS or key.startswith(tuple(k for k in FIXTURE_KEYS if k.endswith(".")))


def expand_image(low: torch.Tensor, hw) -> torch.Tensor:
    """uint8 (B, 3, h, w) grid -> float (B, 3, H, W) in [0, 1]; tests/test_parity_lerobot.py repeats it."""
    return torch.nn.functional.interpolate(
        low.float() / 255.0, size=tuple(hw), mode="bilinear", align_corners=False
    )


def make_batch(seed: int, image2_hw: tuple[int, int], chunk: int, max_action_dim: int):
    g = torch.Generator().manual_seed(seed)
    b = len(TASKS)
    lows = {
        k: torch.randint(0, 256, (b, 3, h // IMAGE_GRID, w // IMAGE_GRID), generator=g, dtype=torch.uint8)
        for k, (h, w) in (("observation.images.image", (256, 256)), ("observation.images.image2", image2_hw))
    }
    batch = {
        "observation.images.image": expand_image(lows["observation.images.image"], (256, 256)),
        "observation.images.image2": expand_image(lows["observation.images.image2"], image2_hw),
        "observation.state": torch.randn(b, 8, generator=g),
        "action": torch.randn(b, chunk, 7, generator=g),
        "task": list(TASKS),
    }
    pad = torch.zeros(b, chunk, dtype=torch.bool)
    pad[1, PAD_AFTER:] = True
    batch["action_is_pad"] = pad
    noise = torch.randn(b, chunk, max_action_dim, generator=g)
    # lerobot's time sampler (Beta(1.5, 1) * 0.999 + 0.001), drawn here so it is explicit
    beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))
    torch.manual_seed(seed + 7)
    time = (beta.sample((b,)) * 0.999 + 0.001).float()
    return batch, noise, time, lows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt", default="tiny_smolvla_ckpt")
    ap.add_argument("--out", default="parity_ref.safetensors")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--image2-hw", default="256x256", help="HxW of the second camera (e.g. 192x256 to exercise padding)"
    )
    ap.add_argument("--fixture", action="store_true", help="keep only FIXTURE_KEYS (the small test fixture)")
    ap.add_argument(
        "--pad-language-to", default=None, help="override config.pad_language_to ('longest' | 'max_length')"
    )
    args = ap.parse_args()
    image2_hw = tuple(int(x) for x in args.image2_hw.split("x"))

    torch.set_num_threads(1)
    policy = SmolVLAPolicy.from_pretrained(args.ckpt)
    policy.eval()
    cfg = policy.config
    if args.pad_language_to:
        cfg.pad_language_to = args.pad_language_to
    model = policy.model
    assert all(v.dtype == torch.float32 for v in policy.state_dict().values() if v.is_floating_point())

    batch, noise, time, lows = make_batch(args.seed, image2_hw, cfg.chunk_size, cfg.max_action_dim)
    out = {f"in.{k}": v.clone() for k, v in batch.items() if k != "task" and k not in lows}
    out.update({f"in.{k}.low": v for k, v in lows.items()})
    out["in.noise"] = noise.clone()
    out["in.time"] = time.clone()

    with torch.no_grad():
        # --- what lerobot feeds the model (same calls as SmolVLAPolicy.forward) ---
        nb = policy.normalize_targets(policy.normalize_inputs(batch))
        images, img_masks = policy.prepare_images(nb)
        state = policy.prepare_state(nb)
        lang_tokens, lang_masks = policy.prepare_language(nb)
        actions_norm = policy.prepare_action(nb)
        out["pre.state_norm"] = nb["observation.state"]  # (B, 8)
        out["pre.state_padded"] = state  # (B, 32)
        out["pre.action_padded"] = actions_norm  # (B, 50, 32)
        for i, (img, m) in enumerate(zip(images, img_masks)):
            out[f"pre.image{i}"] = img  # (B, 3, 64, 64) in [-1, 1]
            out[f"pre.image{i}_mask"] = m
        out["pre.lang_tokens"] = lang_tokens
        out["pre.lang_masks"] = lang_masks

        # --- prefix ---
        embs, pad_m, att_m = model.embed_prefix(images, img_masks, lang_tokens, lang_masks, state=state)
        out["prefix.embs"], out["prefix.pad_masks"], out["prefix.att_masks"] = embs, pad_m, att_m
        att2d = make_att_2d_masks(pad_m, att_m)
        pos = torch.cumsum(pad_m, dim=1) - 1
        out["prefix.att_2d_masks"], out["prefix.position_ids"] = att2d, pos
        (prefix_out, _), kv = model.vlm_with_expert.forward(
            attention_mask=att2d,
            position_ids=pos,
            past_key_values=None,
            inputs_embeds=[embs, None],
            use_cache=True,
            fill_kv_cache=True,
        )
        out["prefix.out"] = prefix_out  # after the VLM final norm
        for li, d in kv.items():
            out[f"prefix.kv.{li}.key"] = d["key_states"]  # (B, P, KVH, D), after RoPE
            out[f"prefix.kv.{li}.value"] = d["value_states"]

        # --- sampling: wrap denoise_step to see every Euler step ---
        steps = []
        orig = model.denoise_step

        def recording_step(prefix_pad_masks, past_key_values, x_t, timestep):
            v = orig(prefix_pad_masks, past_key_values, x_t, timestep)
            steps.append((x_t.clone(), timestep.clone(), v.clone()))
            return v

        model.denoise_step = recording_step
        policy.reset()
        chunk = policy.predict_action_chunk(dict(batch), noise=noise.clone())
        n_chunk_steps = len(steps)
        policy.reset()
        first = policy.select_action(dict(batch), noise=noise.clone())
        model.denoise_step = orig
        steps = steps[:n_chunk_steps]
        out["sample.x_t"] = torch.stack([s[0] for s in steps], 1)  # (B, S, 50, 32): input of step k
        out["sample.time"] = torch.stack([s[1] for s in steps], 1)  # (B, S)
        out["sample.v_t"] = torch.stack([s[2] for s in steps], 1)  # (B, S, 50, 32)
        dt = torch.tensor(-1.0 / cfg.num_steps, dtype=torch.float32)
        x_final = steps[-1][0] + dt * steps[-1][2]
        out["sample.x_final"] = x_final  # normalised, 32 dims
        out["sample.actions"] = chunk  # (B, 50, 7) un-normalised
        out["sample.select_action_first"] = first  # (B, 7)

        # --- training forward (same noise/time) ---
        captured = {}
        hook = model.action_out_proj.register_forward_hook(
            lambda m, i, o: captured.__setitem__("v", o.clone())
        )
        policy.train()
        loss, loss_dict = policy.forward(dict(batch), noise=noise.clone(), time=time.clone())
        policy.eval()
        hook.remove()
        t3 = time[:, None, None]
        out["train.x_t"] = t3 * noise + (1 - t3) * actions_norm
        out["train.u_t"] = noise - actions_norm
        out["train.v_t"] = captured["v"]
        out["train.losses"] = loss_dict["losses_after_forward"]  # (B, 50, 32)
        out["train.loss"] = loss.detach().reshape(())
        valid = ~batch["action_is_pad"]
        lw = out["train.losses"] * valid[..., None]
        out["train.derived.loss_masked_steps_all32"] = lw.mean().reshape(
            ()
        )  # what honouring the pad flag gives
        out["train.derived.loss_masked_steps_dims7"] = (lw[..., :7].sum() / (valid.sum() * 7)).reshape(
            ()
        )  # mean over valid steps and real dims

        # --- self-consistency: joint pass at t=1 with x_t = noise equals the first cached Euler step ---
        captured.clear()
        hook = model.action_out_proj.register_forward_hook(
            lambda m, i, o: captured.__setitem__("v", o.clone())
        )
        model.forward(
            images,
            img_masks,
            lang_tokens,
            lang_masks,
            state,
            actions_norm,
            noise=noise.clone(),
            time=torch.ones(len(TASKS)),
        )
        hook.remove()
        out["check.v_joint_t1"] = captured["v"]

    diff = (out["check.v_joint_t1"] - out["sample.v_t"][:, 0]).abs().max().item()
    sel = (first - chunk[:, 0]).abs().max().item()
    loss_check = abs(out["train.losses"].mean().item() - out["train.loss"].item())
    tensors = {k: v.detach().contiguous() for k, v in out.items() if not args.fixture or in_fixture(k)}
    meta = {
        "tasks": json.dumps(TASKS),
        "seed": str(args.seed),
        "ckpt": args.ckpt,
        "image2_hw": args.image2_hw,
        "image_grid": str(IMAGE_GRID),
        "pad_after": str(PAD_AFTER),
        "pad_language_to": cfg.pad_language_to,
        "lerobot": lerobot.__version__,
        "transformers": transformers.__version__,
        "torch": torch.__version__,
        "num_euler_steps": str(n_chunk_steps),
        "check_joint_vs_cached_max_abs": f"{diff:.3e}",
        "check_select_vs_chunk_max_abs": f"{sel:.3e}",
    }
    save_file(tensors, args.out, metadata=meta)
    print(json.dumps(meta, indent=1))
    for k, v in tensors.items():
        extra = f" std={v.float().std().item():.3g}" if v.is_floating_point() and v.numel() > 1 else ""
        print(f"{k:42s} {str(tuple(v.shape)):22s} {str(v.dtype).replace('torch.', ''):8s}{extra}")
    print("loss", out["train.loss"].item(), "| losses.mean - loss", loss_check)


if __name__ == "__main__":
    main()
