"""bench/speed.py's table: a bench.json -> every ratio beside its target (issue 11's, in ratios()) and the
seconds.

    python -m bench.report docs/bench.json      # the markdown table of a saved run

A target is judged on the median; a paired ratio prints its 95% bootstrap interval (measure.paired) beside it.
"""

import json
import sys
from pathlib import Path


def val(d: dict, key: str):
    """A ratio, with its interval (value, [lo, hi]) where bench recorded one (paired())."""
    return (d[key], d[f"{key}_ci"]) if f"{key}_ci" in d else d[key]


def ratios(r: dict) -> list:
    """(what, measured or (measured, interval), target, comparison) rows; target None: nothing to compare."""
    rows = []
    real, lr, tiny, ev = r.get("real"), r.get("lerobot"), r.get("tiny"), r.get("eval")
    bf16 = bool(real and "moe_bf16_step_s" in real)  # --real-dtypes=fp32 skips bf16
    attention = lambda d: ", bf16-product attention" if d == "bf16" and real.get("bf16_products") else ""
    siglip = (
        (
            "onednn",
            lambda d: "the VLM's linears on oneDNN, GELU fused / torch's default (MKL), GELU apart (",
        ),  # R, S
        (
            "fast",
            lambda d: f"oneDNN linears, GELU fused{attention(d)} / torch's default (MKL, GELU apart, SDPA; ",
        ),
    )
    n = r["config"]["real_repeats"] + r["config"]["pairs"]  # paired sets behind each set-based ratio
    if real and lr:
        rows += [
            (
                f"fp32 step, ours dense / lerobot (median of {n} sets)",
                val(real, "dense_lerobot_fp32_step_ratio"),
                0.85,
                "<=",
            ),
            (
                f"fp32 chunk, ours dense / lerobot (median of {n} sets)",
                val(real, "dense_lerobot_fp32_chunk_ratio"),
                1.0,
                "<=",
            ),
            *(
                [
                    (
                        f"bf16 step, ours MoE / lerobot fp32 (median of {n} sets)",
                        val(real, "moe_bf16_lerobot_fp32_step_ratio"),
                        0.55,
                        "<=",
                    ),
                    (
                        f"bf16 chunk, ours MoE / lerobot fp32 (median of {n} sets)",
                        val(real, "moe_bf16_lerobot_fp32_chunk_ratio"),
                        0.55,
                        "<=",
                    ),
                ]
                if bf16
                else []
            ),
            (
                "peak RSS, ours dense / lerobot (chunk + step)",
                real["peak_rss_mb_dense_fp32"] / lr["step_peak_rss_mb"],
                None,
                "",
            ),
        ]
    if real:
        rows += [
            (
                f"MoE / dense, real size, fp32 chunk (median of {n} pairs)",
                val(real, "moe_dense_fp32_chunk_ratio"),
                1.03,
                "<=",
            ),
            *(
                [
                    (
                        f"MoE / dense, real size, fp32 chunk by its parts (1 + steps x the median of "
                        f"{r['config']['euler_pairs']} "
                        "Euler-step differences / the dense chunk)",
                        val(real, "moe_dense_chunk_by_parts"),
                        1.03,
                        "<=",
                    )
                ]
                if "moe_dense_chunk_by_parts" in real
                else []
            ),
            (
                "MoE / dense, real size, chunk FLOPs (the time ratio without per-op costs)",
                real["moe_dense_chunk_flop_ratio"],
                None,
                "",
            ),
            (
                f"MoE / dense, real size, fp32 step (median of {n} pairs)",
                val(real, "moe_dense_fp32_step_ratio"),
                1.05,
                "<=",
            ),
            *(
                [
                    (
                        "MoE / dense, real size, bf16 chunk",
                        real["moe_bf16_chunk_s"] / real["dense_bf16_chunk_s"],
                        None,
                        "",
                    ),
                    (
                        "MoE / dense, real size, bf16 step",
                        real["moe_bf16_step_s"] / real["dense_bf16_step_s"],
                        None,
                        "",
                    ),
                    ("bf16 / fp32, MoE chunk", real["moe_bf16_chunk_s"] / real["moe_fp32_chunk_s"], None, ""),
                    ("bf16 / fp32, MoE step", real["moe_bf16_step_s"] / real["moe_fp32_step_s"], None, ""),
                ]
                if bf16
                else []
            ),
            (
                "SigLIP (vision, no grad) / dense fp32 step: code lerobot shares",
                real["vision_s"] / real["dense_fp32_step_s"],
                None,
                "",
            ),
            *(
                [
                    (
                        "SigLIP, the VLM's linears on oneDNN / on torch's default (MKL)",
                        real["vision_s"] / real["vision_mkl_s"],
                        None,
                        "",
                    )
                ]
                if "vision_mkl_s" in real
                else []
            ),  # runs O to Q: median of 2 rounds each
            *[
                (
                    f"SigLIP {d}, {what(d)}median of {r['config']['vision_pairs']} pairs)",
                    val(real, f"vision_{key}_default_{d}_ratio"),
                    None,
                    "",
                )
                for key, what in siglip
                for d in ("fp32", "bf16")
                if f"vision_{key}_default_{d}_ratio" in real
            ],
            (
                "prefix recomputed / cached, MoE fp32 chunk",
                real["uncached_chunk_s"] / real["moe_fp32_chunk_s"],
                3.0,
                ">=",
            ),
        ]
    if tiny:
        rows += [
            (
                "MoE / dense FFN fwd+bwd, 720 -> 2048, E=16 r=16 k=1",
                tiny["ffn_moe_s"] / tiny["ffn_dense_s"],
                None,
                "",
            ),
            (
                "MoE / dense, smolvla-tiny train step (VLM frozen, E=16, batch 8)",
                val(tiny, "tiny_step_ratio"),
                1.10,
                "<=",
            ),
            (
                "MoE / dense, smolvla-tiny train step FLOPs (the time ratio without per-op costs)",
                tiny["tiny_step_flop_ratio"],
                None,
                "",
            ),
            (
                "MoE / dense, smolvla-tiny as the offline recipe trains it (all, E=4, batch 16, + AdamW)",
                val(tiny, "tiny_recipe_step_ratio"),
                None,
                "",
            ),
            ("MoE / dense, the same step's FLOPs", tiny["tiny_recipe_step_flop_ratio"], None, ""),
            (
                "MoE / dense, smolvla-tiny chunk at batch 1 (the recipe's E=4, as the offline evaluation "
                "samples)",
                val(tiny, "tiny_chunk_ratio"),
                None,
                "",
            ),
        ]
    if "eval_pairs_ratio" in r:
        rows.append(
            (
                f"eval env steps/s, {max(e['workers'] for e in ev)} workers / "
                f"{min(e['workers'] for e in ev)} "
                f"(median of {len(ev) // 2} adjacent pairs)",
                val(r, "eval_pairs_ratio"),
                1.8,
                ">=",
            )
        )
    elif ev and len(ev) > 1:  # runs before T's: one pair
        rows.append(
            (
                f"eval env steps/s, {ev[-1]['workers']} workers / {ev[0]['workers']}",
                ev[-1]["speedup"],
                1.8,
                ">=",
            )
        )
    return rows


def markdown(r: dict) -> str:
    lines = [
        f"{r['machine']}; torch {r['torch']}, {r['threads']} thread(s); load average {r['load']}"
        + (f"; commit {r['commit']}" if r.get("commit") else ""),
        "",
    ]
    if r.get("real"):
        real, lr = r["real"], r.get("lerobot") or {}
        lines += [
            "| seconds (real size) | lerobot fp32 | dense fp32 | MoE fp32 | dense bf16 | MoE bf16 |",
            "|---|---|---|---|---|---|",
        ]
        for w, b in (("chunk", 1), ("step", r["config"]["real_batch"])):
            cells = [
                f"{real[f'{m}_{d}_{w}_s']:.2f}" if f"{m}_{d}_{w}_s" in real else "-"
                for d in ("fp32", "bf16")
                for m in ("dense", "moe")
            ]
            lr_cell = f"{lr[f'{w}_s']:.2f}" if lr else "-"
            lines.append(
                f"| {w}, batch {b} | {lr_cell} | {cells[0]} | {cells[1]} | {cells[2]} | {cells[3]} |"
            )
        lr_rss = f"{lr['step_peak_rss_mb']:.0f}" if lr else "-"
        lines += [
            f"| peak RSS, dense chunk + step (MB) | {lr_rss} | {real['peak_rss_mb_dense_fp32']:.0f} | | | |"
        ]
        if (
            "peak_gpu_mb_dense_fp32" in real
        ):  # --device=cuda: torch's allocator, fp32 chunk + step at --real-batch
            lines += [
                f"| peak GPU memory, dense chunk + step (MB) | - | "
                f"{real['peak_gpu_mb_dense_fp32']:.0f} | | | |"
            ]
        lines += [""]
        for key, what in (
            ("bf16", "bf16 vs fp32"),
            ("onednn", "the VLM's linears on oneDNN (from run R with SigLIP's GELU fused) vs on MKL, fp32,"),
        ):
            if f"{key}_action_max_abs_err" in real:
                lines += [
                    f"{what} actions (dense, same noise): max abs error "
                    f"{real[f'{key}_action_max_abs_err']:.3g} "
                    f"at max |action| {real['action_max_abs']:.3g}",
                    "",
                ]
    lines += ["| ratio | measured [95% interval] | target | met |", "|---|---|---|---|"]
    for what, v, target, op in ratios(r):
        v, ci = v if isinstance(v, tuple) else (v, None)
        met = "" if target is None else ("yes" if (v <= target if op == "<=" else v >= target) else "NO")
        cell = f"{v:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")
        lines.append(f"| {what} | {cell} | {'' if target is None else f'{op} {target}'} | {met} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(markdown(json.loads(Path(sys.argv[1]).read_text())), end="")
