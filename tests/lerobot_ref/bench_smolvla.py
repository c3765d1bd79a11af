"""Time lerobot 0.3.2's SmolVLA at the published size, random weights, for bench/speed.py (runs in the lerobot
venv).

    python bench_smolvla.py --inputs batch.safetensors --task "..." --threads 1   # then: chunk, step, ...
                                                                                  #   on stdin

A server, so that bench/speed.py can interleave it with ours round by round (this machine's speed drifts by
~20% over minutes; lerobot timed before ours once read 0.81-0.88 for the same code): after a warm-up
chunk and step it prints one JSON line (peak RSS, versions), then answers each stdin line "chunk" or
"step" with that call's seconds (lines "bench: ..."), until stdin closes.

The VLM folder is written here, offline: SmolVLM2-500M's config (vision 768 x 12 layers at 512 px,
text 960 x 32 layers, 15 heads, 5 KV heads, head_dim 64) with build_tiny_smolvlm's tokenizer (token ids
do not change the cost; the language is padded to 48 tokens as ours is). All fp32, VLM frozen,
the expert trained (lerobot's defaults); the step is forward + backward + clip 10 + AdamW.
"""

import argparse
import json
import resource
import sys
import tempfile
import time

import tv_shim  # noqa: F401  (must precede lerobot/transformers)
import torch
from safetensors.torch import load_file
from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor

from build_tiny_smolvla import make_config
from build_tiny_smolvlm import build_tokenizer
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy


def write_real_vlm(out: str):
    tok = build_tokenizer(600)
    cfg = SmolVLMConfig(
        vision_config=dict(
            hidden_size=768,
            intermediate_size=3072,
            num_hidden_layers=12,
            num_attention_heads=12,
            image_size=512,
            patch_size=16,
            torch_dtype="float32",
        ),
        text_config=dict(
            model_type="llama",
            hidden_size=960,
            intermediate_size=2560,
            num_hidden_layers=32,
            num_attention_heads=15,
            num_key_value_heads=5,
            head_dim=64,
            vocab_size=49280,
            rms_norm_eps=1e-5,
            rope_theta=100000.0,
            pad_token_id=tok.pad_token_id,
            tie_word_embeddings=False,
            torch_dtype="float32",
        ),
        scale_factor=4,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        pad_token_id=tok.pad_token_id,
        tie_word_embeddings=False,
        torch_dtype="float32",
    )
    improc = SmolVLMImageProcessor(
        size={"longest_edge": 512},
        max_image_size={"longest_edge": 512},
        do_image_splitting=False,
        image_mean=[0.5] * 3,
        image_std=[0.5] * 3,
        video_sampling={"fps": 1, "max_frames": 4, "video_size": {"longest_edge": 512}},
    )
    cfg.save_pretrained(out)
    SmolVLMProcessor(image_processor=improc, tokenizer=tok, image_seq_len=64).save_pretrained(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--inputs", required=True)  # bench/speed.py's batch: images, state, action, action_is_pad
    ap.add_argument("--task", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--chunk-batch", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    vlm = tempfile.mkdtemp()
    write_real_vlm(vlm)
    cfg = make_config(vlm)
    cfg.num_vlm_layers, cfg.resize_imgs_with_padding, cfg.pad_language_to = 16, (512, 512), "max_length"
    torch.manual_seed(0)
    policy = SmolVLAPolicy(
        cfg,
        dataset_stats={
            k: {"mean": torch.zeros(n), "std": torch.ones(n)}
            for k, n in (("observation.state", 8), ("action", 7))
        },
    )
    t = load_file(args.inputs)
    batch = {**t, "task": [args.task] * t["observation.state"].shape[0]}
    obs = {k: v[: args.chunk_batch] for k, v in t.items() if k.startswith("observation.")}
    obs["task"] = [args.task] * args.chunk_batch
    chunk = lambda: policy.predict_action_chunk(dict(obs))  # noqa: E731
    chunk()  # warm-up, and the peak RSS of inference alone
    out = {"chunk_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-10)  # lerobot's own

    def step():
        policy.train()  # predict_action_chunk switched it to eval
        loss, _ = policy.forward(dict(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        opt.zero_grad(set_to_none=True)

    step()
    out["step_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["trainable"] = sum(p.numel() for p in params)
    import lerobot
    import transformers

    out["versions"] = {
        "lerobot": lerobot.__version__,
        "transformers": transformers.__version__,
        "torch": torch.__version__,
    }
    print("bench:", json.dumps(out), flush=True)  # the prefix: lerobot may print on stdout too
    for line in sys.stdin:  # one timed call per request
        fn = {"chunk": chunk, "step": step}[line.strip()]
        t = time.perf_counter()
        fn()
        print("bench:", time.perf_counter() - t, flush=True)


if __name__ == "__main__":
    main()
