"""Hand-run mutation check (not collected by pytest, not in CI): does the suite catch the bugs that matter?

    python tests/mutations.py              # every mutation: apply to a temporary copy, run its tests
    python tests/mutations.py --only rope_sign,z_loss_no_lse
    python tests/mutations.py --check      # only check that every pattern occurs exactly once

Each entry is one realistic bug: (id, file, old, new, tests). `old` must occur exactly once in `file`: after a
refactor moves the code, the runner says "pattern not found" (update the entry), never a false "survived".
The real code must pass every entry's tests first (the baseline), else the run stops. A mutation is caught
when at least one of its tests fails; the table says which. The entries follow the code: the plain maths
(lora_moe.py, layers.py, ...) and its fast drop-ins (fast/) each have their own. The last full run's result
is in the commit that made it (git log -- tests/mutations.py). Last full run (2026-12-21, after the
redesign, split over three processes after one shared baseline): caught 66/66.
"""

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARITY = "tests/test_parity_lerobot.py::test_matches_stored_lerobot_reference"
MODEL = "tests/test_model.py"
BAD = "tests/test_bad_inputs.py"

MUTATIONS = [
    # ---- analysis/mutual_information.py: the p rule and the purity axes (issue 36's list) ----
    (
        "p_value_without_plus_one",
        "analysis/mutual_information.py",
        '"p": float((1 + (null >= observed - 1e-12).sum()) / (1 + len(null))),',
        '"p": float((null >= observed - 1e-12).sum() / len(null)),',
        ["tests/test_alignment.py::test_the_permutation_p_counts_the_observation_and_ties_against_it"],
    ),
    (
        "purity_over_the_wrong_axis",
        "analysis/mutual_information.py",
        "return float(table.max(1).sum() / table.sum())",
        "return float(table.max(0).sum() / table.sum())",
        ["tests/test_alignment.py::test_purity_reads_experts_and_inverse_purity_reads_skills"],
    ),
    # ---- caught only by the lerobot parity test before the fixture was stored ----
    (
        "image_sqrt_d",
        "smolvla.py",
        "embs.append(image_tokens * math.sqrt(image_tokens.shape[-1]))",
        "embs.append(image_tokens)",
        [PARITY],
    ),
    (
        "state_token_first",
        "smolvla.py",
        "        embs.append(state_token[:, None])\n        pads.append(torch.ones_like(pads[-1][:, :1]))",
        "        embs.insert(0, state_token[:, None])\n"
        "        pads.insert(0, torch.ones_like(pads[-1][:, :1]))",
        [PARITY],
    ),
    (
        "time_sin_cos_swapped",
        "layers.py",
        "torch.cat([arg.sin(), arg.cos()], dim=1)",
        "torch.cat([arg.cos(), arg.sin()], dim=1)",
        [PARITY],
    ),
    (
        "rope_sign",
        "layers.py",
        "[x1 * cos - x2 * sin, x2 * cos + x1 * sin]",
        "[x1 * cos + x2 * sin, x2 * cos - x1 * sin]",
        [PARITY],
    ),
    (
        "attention_scale_plus_half",
        "layers.py",
        "        scale=head_dim**-0.5,\n    )  # (B, Hq, Lq, d)",
        "        scale=head_dim**0.5,\n    )  # (B, Hq, Lq, d)",
        [PARITY],
    ),  # the SDPA path (attend_einsum is the reference)
    (
        "images_in_0_1",
        "policy.py",
        "resize_with_pad(img, cfg.image_size) * 2.0 - 1.0",
        "resize_with_pad(img, cfg.image_size)",
        [PARITY],
    ),
    (
        "cameras_swapped",
        "policy.py",
        "for key in cfg.image_keys:",
        "for key in reversed(cfg.image_keys):",
        [PARITY],
    ),
    (
        "unnormalise_no_mean",
        "policy.py",
        "x0[:, :, : cfg.action_dim] * self.action_std + self.action_mean",
        "x0[:, :, : cfg.action_dim] * self.action_std",
        [PARITY],
    ),
    (
        "loss_over_all_32_dims",
        "policy.py",
        "< cfg.action_dim  # (D,)",
        "< cfg.max_action_dim  # (D,)",
        [PARITY],
    ),
    (
        "loss_ignores_action_is_pad",
        "policy.py",
        'valid = ~inputs["is_pad"][:, :, None] & valid_dim',
        'valid = torch.ones_like(inputs["is_pad"])[:, :, None] & valid_dim',
        [PARITY],
    ),
    (
        "velocity_target_args_swapped",
        "policy.py",
        "u = fm.velocity_target(actions, noise)",
        "u = fm.velocity_target(noise, actions)",
        [PARITY],
    ),
    (
        "no_trailing_newline",
        "policy.py",
        '[t if t.endswith("\\n") else t + "\\n" for t in tasks]',
        "tasks",
        [PARITY],
    ),
    # ---- survived everything before issue 8 ----
    (
        "state_norm_no_eps",
        "policy.py",
        "(state - self.state_mean) / (self.state_std + NORM_EPS)",
        "(state - self.state_mean) / self.state_std",
        [f"{MODEL}::test_constant_state_dimension_normalises_to_finite_values"],
    ),
    (
        "router_pool_counts_pads",
        "layers.py",
        "pooled = (final * real).sum(dim=1) / real.sum(dim=1)",
        "pooled = final.mean(dim=1)",
        [f"{MODEL}::test_routing_alone_equals_routing_inside_a_padded_batch"],
    ),
    (
        "trainable_ckpt_drops_stats",
        "checkpoint.py",
        "keep = {n for n, p in policy.named_parameters() if p.requires_grad} | {\n"
        "            n for n, _ in policy.named_buffers()\n        }",
        "keep = {n for n, p in policy.named_parameters() if p.requires_grad}",
        [f"{MODEL}::test_stats_survive_a_trainable_only_save"],
    ),
    (
        "resume_start_not_times_grad_accum",
        "train.py",
        "            start * cfg.grad_accum,\n            rank,",
        "            start,\n            rank,",
        ["tests/test_train.py::test_resume_matches_an_uninterrupted_run"],
    ),
    (
        "settle_closes_gripper",
        "sim/libero_env.py",
        "SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1.0])",
        "SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, 1.0])",
        ["tests/test_libero_env.py::test_settle_opens_the_gripper_and_plus_one_closes_it"],
    ),
    (
        "warmup_off_by_one",
        "train.py",
        "return cfg.lr * (step + 1) / cfg.warmup_steps",
        "return cfg.lr * step / cfg.warmup_steps",
        ["tests/test_train.py::test_lr_warmup_and_cosine_by_hand"],
    ),
    (
        "loss_not_divided_by_grad_accum",
        "train.py",
        "(loss / cfg.grad_accum).backward()",
        "loss.backward()",
        ["tests/test_train.py::test_accumulating_two_copies_of_a_batch_gives_its_gradient"],
    ),
    (
        "z_loss_no_lse",
        "router.py",
        "routing.logits.logsumexp(dim=-1).pow(2).mean()",
        "routing.logits.pow(2).mean()",
        ["tests/test_maths.py::test_z_loss_hand_computed"],
    ),
    # ---- lora_moe.py: eq. (1) as written (the plain module; fast/fused_lora.py's entries below) ----
    (
        "plain_lora_unscaled",
        "lora_moe.py",
        "return wx + self.scale * (x @ A.transpose(-1, -2))",
        "return wx + (x @ A.transpose(-1, -2))",
        ["tests/test_maths.py::test_lora_shapes_scale_and_equation_one"],
    ),
    (
        "plain_mix_without_base",
        "lora_moe.py",
        "(w[:, :, None, None] * (ffn_e - base[:, None])).sum(dim=1)",
        "(w[:, :, None, None] * ffn_e).sum(dim=1)",
        ["tests/test_maths.py::test_lora_shapes_scale_and_equation_one"],
    ),
    (
        "plain_down_reads_base_hidden",
        "lora_moe.py",
        'self.adapted("down", h_e, self.down_proj(h_e), indices)',
        'self.adapted("down", h_e, self.down_proj(self.activation(g) * u)[:, None], indices)',
        ["tests/test_maths.py::test_moe_gradients_are_equation_one"],
    ),
    (
        "top_one_router_grad_sign",
        "fast/fused_lora.py",
        "h_diff = h_e - act(g) * u",
        "h_diff = act(g) * u - h_e",
        ["tests/test_maths.py::test_moe_gradients_are_equation_one"],
    ),
    (
        "router_grad_rounding_at_init",
        "fast/fused_lora.py",
        "h_diff = h_e - act(g) * u",
        "h_diff = torch.addcmul(h_e, act(g), u, value=-1.0)",
        ["tests/test_maths.py::test_router_gradient_is_exactly_zero_at_init"],
    ),
    (
        "top_one_router_grad_sees_down_delta",
        "fast/fused_lora.py",
        "grad_w = (grad_mix * h_diff)",
        "grad_w = (grad * h_diff)",
        ["tests/test_maths.py::test_moe_gradients_are_equation_one"],
    ),
    (
        "top_one_no_router_grad",
        "fast/fused_lora.py",
        "dA_u, dB_u, grad_w, None, None",
        "dA_u, dB_u, None, None, None",
        ["tests/test_maths.py::test_moe_gradients_are_equation_one"],
    ),
    (
        "silu_grad_dropped",
        "fast/fused_lora.py",
        "return torch.ops.aten.silu_backward(grad, pre)",
        "return grad",
        ["tests/test_maths.py::test_moe_gradients_are_equation_one"],
    ),
    (
        "lora_delta_dw_sign",
        "fast/fused_lora.py",
        "dw = None if w is None else (dzw * z)",
        "dw = None if w is None else -(dzw * z)",
        ["tests/test_maths.py::test_moe_gradients_are_equation_one"],
    ),
    (
        "lora_delta_dA_unweighted",
        "fast/fused_lora.py",
        "dz = dzw if w is None else dzw * w",
        "dz = dzw",
        ["tests/test_maths.py::test_moe_gradients_are_equation_one"],
    ),
    (
        "sampling_top_one_unscaled",
        "fast/fused_lora.py",
        "top_one_hidden(*args, self.scale, self.activation, inplace=True)",
        "top_one_hidden(*args, 1.0, self.activation, inplace=True)",
        ["tests/test_maths.py::test_lora_shapes_scale_and_equation_one"],
    ),
    (
        "sampling_in_place_on_a_view",
        "fast/fused_lora.py",
        "self.lora(name, picks(x), picks(base), indices)",
        "self.lora(name, picks(x), picks(base), indices, inplace=True)",
        ["tests/test_maths.py::test_lora_shapes_scale_and_equation_one"],
    ),
    (
        "onednn_under_autograd",
        "fast/cpu_kernels.py",
        "if not ONEDNN or graph or",
        "if not ONEDNN or",
        ["tests/test_speed_paths.py::test_onednn_linear_runs_only_without_a_gradient_and_equals_f_linear"],
    ),
    (
        "onednn_under_autocast",
        "fast/cpu_kernels.py",
        'if torch.is_autocast_enabled("cpu"):',
        "if False:",
        ["tests/test_speed_paths.py::test_onednn_linear_runs_only_without_a_gradient_and_equals_f_linear"],
    ),
    (
        "onednn_drops_bias",
        "fast/cpu_kernels.py",
        "_linear_pointwise(x, self.weight, self.bias,",
        "_linear_pointwise(x, self.weight, None,",
        [
            "tests/test_parity_lerobot.py::"
            "test_matches_stored_lerobot_reference_with_every_vlm_linear_on_onednn"
        ],
    ),
    (
        "onednn_gelu_dropped",
        "fast/cpu_kernels.py",
        '"gelu", [], "tanh")',
        '"none", [], "")',
        [
            "tests/test_speed_paths.py::"
            "test_siglip_mlp_fuses_its_gelu_on_onednn_only_without_a_gradient_and_equals_transformers",
            "tests/test_parity_lerobot.py::"
            "test_matches_stored_lerobot_reference_with_every_vlm_linear_on_onednn",
        ],
    ),
    (
        "onednn_bf16_unchecked",
        "fast/cpu_kernels.py",
        "bf16 = autocast_bf16 and ONEDNN_BF16 and",
        "bf16 = autocast_bf16 and",
        [
            "tests/test_speed_paths.py::"
            "test_siglip_mlp_fuses_its_gelu_on_onednn_only_without_a_gradient_and_equals_transformers"
        ],
    ),
    (
        "bf16_attention_unscaled",
        "fast/cpu_kernels.py",
        "beta=0, alpha=scaling\n",
        "beta=0, alpha=1.0\n",
        [
            "tests/test_speed_paths.py::"
            "test_bf16_product_attention_blocks_heads_runs_only_where_it_should_and_stays_near_flash_error"
        ],
    ),
    (
        "bf16_attention_last_block_dropped",
        "fast/cpu_kernels.py",
        "range(0, batch * heads, step)",
        "range(0, batch * heads - step, step)",
        [
            "tests/test_speed_paths.py::"
            "test_bf16_product_attention_blocks_heads_runs_only_where_it_should_and_stays_near_flash_error"
        ],
    ),
    (
        "bf16_attention_under_autograd",
        "fast/cpu_kernels.py",
        "        or query.dtype != torch.bfloat16\n        or graph\n",
        "        or query.dtype != torch.bfloat16\n",
        [
            "tests/test_speed_paths.py::"
            "test_bf16_product_attention_blocks_heads_runs_only_where_it_should_and_stays_near_flash_error"
        ],
    ),
    (
        "bf16_attention_gqa_unchecked",
        "fast/cpu_kernels.py",
        "        or key.shape != query.shape\n",
        "",
        [
            "tests/test_speed_paths.py::"
            "test_bf16_product_attention_blocks_heads_runs_only_where_it_should_and_stays_near_flash_error"
        ],
    ),
    (
        "bf16_products_unchecked",
        "fast/cpu_kernels.py",
        "        not (ONEDNN and BF16_PRODUCTS)\n",
        "        not ONEDNN\n",
        [
            "tests/test_speed_paths.py::"
            "test_bf16_product_attention_blocks_heads_runs_only_where_it_should_and_stays_near_flash_error"
        ],
    ),
    (
        "bf16_attention_ignores_mask",
        "fast/cpu_kernels.py",
        "        or attention_mask is not None\n        or dropout\n",
        "        or dropout\n",
        [
            "tests/test_speed_paths.py::"
            "test_bf16_product_attention_blocks_heads_runs_only_where_it_should_and_stays_near_flash_error"
        ],
    ),
    (
        "router_sees_action_ignored_at_sampling",
        "policy.py",
        "if not decisions or cfg.router_sees_action:",
        "if not decisions:",
        [f"{MODEL}::test_router_can_see_the_noised_chunk"],
    ),
    (
        "chunk_expert_first_step",
        "router.py",
        "    if routing.steps is None:\n        return routing.indices[:, 0]",
        "    if True:\n        return routing.indices[:, 0]",
        [
            f"{MODEL}::test_router_can_see_the_noised_chunk",
            "tests/test_alignment.py::"
            "test_a_router_that_sees_the_chunk_is_scored_by_the_expert_most_steps_used",
        ],
    ),
    (
        "chunk_actions_cross_episodes",
        "analysis/skill_chunks.py",
        "last[starts][:, None])",
        "len(action) - 1)",
        ["tests/test_alignment.py::test_chunk_actions_are_the_executed_frames_of_its_own_episode"],
    ),
    (
        "forced_loss_ignores_padding",
        "analysis/alignment.py",
        '                ~inp["is_pad"][:, :, None]\n                & (torch.arange(',
        "                True\n                & (torch.arange(",
        ["tests/test_alignment.py::test_forced_losses_are_each_forced_experts_flow_matching_loss"],
    ),
    (
        "forced_loss_not_forced",
        "analysis/alignment.py",
        "policy.route(context, suffix, e)",
        "policy.route(context, suffix)",
        ["tests/test_alignment.py::test_forced_losses_are_each_forced_experts_flow_matching_loss"],
    ),
    (
        "routed_chunks_drop_the_losses",
        "analysis/alignment.py",
        '**({"losses": self.losses} if self.losses is not None else {}),',
        "**{},",
        ["tests/test_alignment.py::test_a_saved_routing_rescores_to_the_same_report_without_the_policy"],
    ),
    (
        "routed_chunks_lose_the_frame_skills",
        "analysis/alignment.py",
        "bins, traj, steps)",
        "bins, None, steps)",
        ["tests/test_alignment.py::test_a_saved_routing_rescores_to_the_same_report_without_the_policy"],
    ),
    (
        "suite_pool_unbalanced",
        "data/batches.py",
        "np.rint(counts.max() / counts)",
        "np.rint(counts / counts)",
        ["tests/test_data.py::test_suite_balanced_stream_draws_each_suite_about_equally"],
    ),
    (
        "bench_cuda_unchecked",
        "bench/speed.py",
        'if cfg.device == "cuda" and not torch.cuda.is_available():',
        "if False:",
        ["tests/test_bad_inputs.py::test_bad_bench_flags_are_refused"],
    ),
    (
        "bench_libero_unchecked",
        "bench/speed.py",
        'cfg.eval_workers and importlib.util.find_spec("libero") is None',
        "False",
        ["tests/test_bad_inputs.py::test_bad_bench_flags_are_refused"],
    ),
    (
        "bench_saved_only_at_the_end",
        "bench/speed.py",
        "    save(r, cfg.out)\n    if cfg.eval_workers:",
        "    if cfg.eval_workers:",
        ["tests/test_bad_inputs.py::test_bench_keeps_the_parts_it_finished_when_a_later_part_fails"],
    ),
    # ---- issue 36: edits the suite let through, and the new guards ----
    (
        "delta_adds_normalised_state",
        "policy.py",
        'self.to_delta(actions, inputs["raw_state"], sign=1.0)',
        'self.to_delta(actions, inputs["state"], sign=1.0)',
        [f"{MODEL}::test_delta_actions_add_back_the_raw_state_under_real_stats"],
    ),
    (
        "action_norm_no_eps",
        "policy.py",
        "(action - self.action_mean) / (self.action_std + NORM_EPS)",
        "(action - self.action_mean) / self.action_std",
        [f"{MODEL}::test_constant_action_dimension_normalises_to_finite_values"],
    ),
    (
        "recovery_takes_the_first_complete",
        "fileio.py",
        "return Path(max(complete)[1]) if complete else None",
        "return Path(complete[0][1]) if complete else None",
        [
            "tests/test_kill_resume.py::"
            "test_a_kill_between_marking_incoming_and_moving_ckpt_aside_resumes_from_the_newer_one"
        ],
    ),
    (
        "run_lock_shared",
        "fileio.py",
        "fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)",
        "fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)",
        [
            "tests/test_train.py::"
            "test_two_trainings_on_one_folder_one_runs_and_a_killed_owner_leaves_a_lock_resume_takes"
        ],
    ),
    (
        "camera_order_sorted",
        "checkpoint.py",
        'return {"image_keys": cams}',
        'return {"image_keys": tuple(sorted(cams))}',
        [f"{BAD}::test_a_lerobot_checkpoints_camera_order_is_followed"],
    ),
    (
        "save_misses_safetensor_error",
        "checkpoint.py",
        "except (OSError, SafetensorError) as e:\n        last",
        "except OSError as e:\n        last",
        [f"{BAD}::test_a_full_disk_during_a_save_keeps_the_last_checkpoint_and_says_the_space_needed"],
    ),
    (
        "stop_signal_ignored",
        "train.py",
        "            or bool(signalled)\n        )",
        "        )",
        ["tests/test_train.py::test_a_stop_signal_saves_a_checkpoint_and_exits_128_plus_the_signal"],
    ),
    (
        "run_name_dotdot_accepted",
        "train.py",
        '".." not in parts and ',
        "",
        [f"{BAD}::test_a_run_name_that_leaves_the_out_dir_is_refused"],
    ),
    (
        "init_from_backbone_ignored",
        "train.py",
        "    else:\n        cfg = backbone_from_init(cfg, argv)",
        "    else:\n        pass",
        [f"{BAD}::test_init_from_fixes_the_backbone"],
    ),
    (
        "fully_padded_batch_accepted",
        "policy.py",
        "if is_pad.bool().all():",
        "if False:",
        [f"{BAD}::test_bad_library_calls_name_the_argument"],
    ),
    (
        "negative_std_accepted",
        "policy.py",
        "if (std < 0).any():",
        "if False:",
        [f"{BAD}::test_bad_normalisation_stats_are_refused_and_the_old_ones_kept"],
    ),
    (
        "nan_noise_accepted",
        "policy.py",
        "    if not torch.isfinite(x).all():",
        "    if False:",
        [f"{BAD}::test_bad_library_calls_name_the_argument"],
    ),
]

IGNORE = shutil.ignore_patterns(
    ".git", ".ci-venv", ".venv", "__pycache__", ".pytest_cache", "runs", "outputs", "*.egg-info"
)


def check_patterns() -> list[str]:
    """Every `old` occurs exactly once in its file; returns the problems."""
    problems, ids = [], set()
    for mid, file, old, new, tests in MUTATIONS:
        if mid in ids:
            problems.append(f"{mid}: duplicate id")
        ids.add(mid)
        n = (ROOT / file).read_text().count(old)
        if n != 1:
            problems.append(
                f"{mid}: pattern {'not found' if n == 0 else f'found {n} times'} in {file}: {old!r}"
            )
        for t in tests:
            if not (ROOT / t.split("::")[0]).is_file():
                problems.append(f"{mid}: no test file {t}")
    return problems


def run_tests(tree: Path, tests: list[str]) -> tuple[int, list[str], str]:
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rfE", "-x", *tests]
    p = subprocess.run(cmd, cwd=tree, capture_output=True, text=True)
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", p.stdout, flags=re.M)
    return p.returncode, failed, p.stdout[-1500:] + p.stderr[-1500:]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help="comma-separated mutation ids")
    ap.add_argument("--check", action="store_true", help="only check the patterns")
    ap.add_argument(
        "--no-baseline", action="store_true", help="skip running the tests on the real code first"
    )
    args = ap.parse_args()
    problems = check_patterns()
    if problems:
        sys.exit("pattern problems (update the entries to the current code):\n  " + "\n  ".join(problems))
    chosen = [m for m in MUTATIONS if not args.only or m[0] in args.only.split(",")]
    if args.only and len(chosen) != len(args.only.split(",")):
        sys.exit(f"unknown ids in --only; known: {[m[0] for m in MUTATIONS]}")
    if args.check:
        print(f"{len(MUTATIONS)} patterns, each found exactly once")
        return
    with tempfile.TemporaryDirectory(prefix="mutations.") as tmp:
        tree = Path(tmp) / "repo"
        shutil.copytree(ROOT, tree, ignore=IGNORE)
        if not args.no_baseline:
            tests = sorted({t for m in chosen for t in m[4]})
            rc, failed, tail = run_tests(tree, tests)
            if rc != 0:
                sys.exit(f"the real code fails its tests ({failed}); fix that first:\n{tail}")
            print(f"baseline: {len(tests)} tests pass on the real code")
        rows = []
        for mid, file, old, new, tests in chosen:
            path = tree / file
            original = path.read_text()
            path.write_text(original.replace(old, new))
            t0 = time.time()
            try:
                rc, failed, tail = run_tests(tree, tests)
            finally:
                path.write_text(original)
            caught = rc != 0
            by = ", ".join(f.split("::")[-1] for f in failed) or (f"pytest exit {rc}" if caught else "-")
            rows.append((mid, caught, by))
            print(
                f"{'CAUGHT  ' if caught else 'SURVIVED'} {mid:40s} {time.time() - t0:5.0f}s  {by}", flush=True
            )
            if not caught:
                print(tail)
    n = sum(c for _, c, _ in rows)
    print(
        f"\ncaught {n}/{len(rows)}"
        + ("" if n == len(rows) else ": survived " + ", ".join(m for m, c, _ in rows if not c))
    )
    sys.exit(0 if n == len(rows) else 1)


if __name__ == "__main__":
    main()
