"""The README.md model card every checkpoint folder of ours carries, so that the folder pushed as it stands
(`huggingface-cli upload owner/name FOLDER`) is a usable hub repo that says how it was made.

    ---                                   YAML front matter, as the hub reads it
    library_name, tags, datasets, base_model, license (only when the base checkpoint's is known)
    ---
    how to load it; the version stamp (config.json's "written_by"); the model config; how it was trained
    (dataset and fingerprint, steps, final losses: checkpoint.save_checkpoint reads them from the run
    folder); the LIBERO success table between EVAL_BEGIN / EVAL_END (add_evaluation, from eval_libero.py).

from_pretrained never reads the card: config.json stays the one source of the policy; the card is for people.
"""

import re
from pathlib import Path

from fileio import write_text

# licences of the published starts (their hub cards); a start not listed leaves the licence out
BASE_LICENSES = {
    "lerobot/smolvla_base": "apache-2.0",
    "lerobot/pi0": "apache-2.0",
    "lerobot/pi0_base": "apache-2.0",
}
CONFIG_FIELDS = (
    "backbone",
    "num_experts",
    "top_k",
    "lora_rank",
    "lora_alpha",
    "lora_targets",
    "router_input",
    "router_sees_action",
    "lb_coef",
    "chunk_size",
    "num_steps",
    "state_dim",
    "action_dim",
    "image_keys",
    "image_size",
    "vlm_model_name",
    "num_vlm_layers",
    "delta_action_dims",
)
EVAL_BEGIN, EVAL_END = "<!-- evaluation: begin (eval_libero.py --update-card) -->", "<!-- evaluation: end -->"


def is_hub_id(name) -> bool:
    """'owner/name', not a path: what the hub's front matter may name (a local folder means nothing there)."""
    return (
        bool(name)
        and re.fullmatch(r"[\w.-]+/[\w.-]+", str(name)) is not None
        and not Path(str(name)).exists()
    )


def front_matter(config: dict, training: dict | None, init_from: str | None) -> list:
    moe = config.get("num_experts", 0) > 0
    tags = ["robotics", "vla", "flow-matching", "lerobot", config["backbone"].removesuffix("-tiny"), "libero"]
    tags.append("mixture-of-experts" if moe else "dense")
    lines = ["---", "library_name: vla-moe", "pipeline_tag: robotics", "tags:"] + [f"- {t}" for t in tags]
    dataset = (training or {}).get("dataset")
    if is_hub_id(dataset):
        lines += ["datasets:", f"- {dataset}"]
    if is_hub_id(init_from):
        lines.append(f"base_model: {init_from}")
        if init_from in BASE_LICENSES:
            lines.append(f"license: {BASE_LICENSES[init_from]}")
    return lines + ["---"]


def render(meta: dict, training: dict | None = None, evaluation: str | None = None) -> str:
    """The card's text from config.json's meta ({"config", "init_from", "written_by"}), what training
    knows ({"dataset", "fingerprint", "step", "steps", "losses": {...}}) and a markdown success table."""
    config, init_from = meta["config"], meta.get("init_from")
    kind = (
        f"MoE, E={config['num_experts']} LoRA experts, top-{config['top_k']}"
        if config.get("num_experts")
        else "dense"
    )
    lines = front_matter(config, training, init_from) + [
        "",
        f"# {config['backbone']} VLA policy ({kind})",
        "",
        'A policy of vla-moe ("Emergent Compositional Skills in Mixture-of-Experts VLAs"): '
        "the SmolVLA / pi0 flow-matching VLA with a LoRA mixture of experts in the action expert's FFN.",
        "",
        "```python",
        "from policy import VLAPolicy  # the vla-moe repository",
        "",
        "policy = VLAPolicy.from_pretrained(\"OWNER/NAME\")  # this repo's id, or the folder's path",
        "```",
        "",
    ]
    if init_from:
        lines += [
            f"This checkpoint stores only what training changed; the frozen weights load from `{init_from}`"
            + (
                ""
                if is_hub_id(init_from)
                else " (a local folder: copy it beside this one, or the load fails)"
            )
            + ".",
            "",
        ]
    stamp = meta.get("written_by", {})
    if stamp:
        lines += ["Written by " + ", ".join(f"{k} {v}" for k, v in stamp.items()) + ".", ""]
    lines += ["## Config", "", "| field | value |", "|---|---|"]
    lines += [f"| {k} | `{config[k]}` |" for k in CONFIG_FIELDS if k in config]
    if training:
        losses = training.get("losses", {})
        lines += [
            "",
            "## Training",
            "",
            f"- dataset: `{training.get('dataset')}` (fingerprint "
            f"`{training.get('fingerprint')}`: sha1 of every frame's episode and task index)",
            f"- steps: {training.get('step')} of {training.get('steps')}",
        ]
        lines += [f"- final {k}: {v:.4g}" for k, v in losses.items()]
        if training.get("train_config"):
            lines += [
                "",
                "<details><summary>train.py config</summary>",
                "",
                "```json",
                training["train_config"],
                "```",
                "</details>",
            ]
        lines += [
            "",
            "A run checkpoint (`run/ckpt`) also holds `train_state.pt` (the optimiser state), which "
            "a hub repo does not need: `huggingface-cli upload OWNER/NAME FOLDER --exclude train_state.pt`.",
        ]
    lines += ["", "## Evaluation", "", EVAL_BEGIN, evaluation or "No evaluation yet.", EVAL_END, ""]
    return "\n".join(lines)


def add_evaluation(folder, table: str, source: str):
    """Replace the card's evaluation section in `folder`/README.md by `table` (markdown), naming its source.

    The rest of the card is kept; the file is replaced atomically (a temp file renamed over it)."""
    path = Path(folder) / "README.md"
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing: only checkpoints saved by this project carry a model card"
        )
    text = path.read_text()
    if EVAL_BEGIN not in text or EVAL_END not in text:
        raise ValueError(
            f"{path} has no evaluation section ({EVAL_BEGIN!r}): was it edited by hand? Re-save it"
        )
    head, rest = text.split(EVAL_BEGIN, 1)
    tail = rest.split(EVAL_END, 1)[1]
    body = f"LIBERO success rate, % (successes / episodes), from `{source}`:\n\n{table}"
    write_text(path, head + EVAL_BEGIN + "\n" + body + "\n" + EVAL_END + tail)
