"""Build a tiny, offline SmolVLM folder (config + tokenizer + processor, no weights).

Run in the lerobot venv:  python build_tiny_smolvlm.py --out tiny_smolvlm
The folder is what SmolVLAConfig.vlm_model_name points at with load_vlm_weights=False: lerobot reads
AutoConfig and AutoProcessor from it and builds a randomly initialised SmolVLMForConditionalGeneration.
"""

import argparse
import random

import tv_shim  # noqa: F401  (must precede transformers)
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import (
    AutoConfig,
    AutoProcessor,
    AutoTokenizer,
    LlamaConfig,
    PreTrainedTokenizerFast,
    SmolVLMConfig,
    SmolVLMImageProcessor,
    SmolVLMProcessor,
)
from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig

# Special tokens in id order: the SmolVLM processor looks up the image ones by name, SmolVLA reads
# tokenizer.fake_image_token_id / global_image_token_id (set via extra_special_tokens below).
SPECIAL = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<fake_token_around_image>",
    "<image>",
    "<global-img>",
    "<end_of_utterance>",
]
SPECIAL += [f"<row_{r}_col_{c}>" for r in range(1, 5) for c in range(1, 5)]


def libero_like_instructions(n: int, seed: int = 0) -> list[str]:
    """A few hundred LIBERO-style task strings to train the tiny BPE on."""
    rng = random.Random(seed)
    objs = [
        "black bowl",
        "plate",
        "ketchup",
        "alphabet soup",
        "cream cheese",
        "butter",
        "milk",
        "tomato sauce",
        "orange juice",
        "bbq sauce",
        "salad dressing",
        "wine bottle",
        "mug",
        "white mug",
        "yellow and white mug",
        "chocolate pudding",
        "frying pan",
        "moka pot",
        "book",
        "caddy",
        "basket",
        "tray",
        "cabinet",
        "drawer",
        "microwave",
        "stove",
    ]
    places = [
        "on the plate",
        "in the basket",
        "on the stove",
        "on top of the cabinet",
        "in the top drawer of the cabinet",
        "on the wooden cabinet",
        "in the tray",
        "on the left plate",
        "on the right plate",
        "in the microwave",
        "on the cookie box",
    ]
    verbs = [
        "pick up the {o} and place it {p}",
        "put the {o} {p}",
        "put both the {o} and the {o2} {p}",
        "turn on the stove",
        "open the drawer",
        "open the middle drawer of the cabinet",
        "close the top drawer of the cabinet",
        "push the {o} to the front of the stove",
        "put the {o} on top of the {o2}",
        "pick the {o} from the table center and place it {p}",
    ]
    out = []
    for _ in range(n):
        v = rng.choice(verbs)
        out.append(v.format(o=rng.choice(objs), o2=rng.choice(objs), p=rng.choice(places)))
    return out


def build_tokenizer(vocab_size: int) -> PreTrainedTokenizerFast:
    # Byte-level BPE like SmolLM/GPT2: every string (and the trailing "\n") encodes without <unk>.
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=SPECIAL,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    text = [s + "\n" for s in libero_like_instructions(600)]
    tok.train_from_iterator(text, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        bos_token="<|endoftext|>",
        eos_token="<|endoftext|>",
        unk_token="<|endoftext|>",
        pad_token="<|im_end|>",
        additional_special_tokens=SPECIAL[3:],
        extra_special_tokens={
            "fake_image_token": "<fake_token_around_image>",
            "image_token": "<image>",
            "global_image_token": "<global-img>",
            "end_of_utterance_token": "<end_of_utterance>",
        },
        model_max_length=8192,
        padding_side="right",
    )
    return fast


def build_config(tok: PreTrainedTokenizerFast, text_layers: int) -> SmolVLMConfig:
    # Small enough that the saved checkpoint is a ~400 KB test fixture (tests/fixtures/smolvla_lerobot).
    vision = SmolVLMVisionConfig(
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        image_size=64,
        patch_size=8,
        torch_dtype="float32",
    )
    text = LlamaConfig(
        vocab_size=len(tok),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=text_layers,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=8,
        rms_norm_eps=1e-5,
        rope_theta=100000.0,  # SmolVLM2 value; SmolVLA ignores it (hard-coded 10000)
        max_position_embeddings=8192,
        hidden_act="silu",
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
        tie_word_embeddings=False,
        torch_dtype="float32",
    )
    return SmolVLMConfig(
        vision_config=vision.to_dict(),
        text_config=text.to_dict(),
        scale_factor=4,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        pad_token_id=tok.pad_token_id,
        tie_word_embeddings=False,
        torch_dtype="float32",
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="tiny_smolvlm")
    ap.add_argument("--vocab-size", type=int, default=320)
    ap.add_argument("--text-layers", type=int, default=4)
    args = ap.parse_args()

    tok = build_tokenizer(args.vocab_size)
    cfg = build_config(tok, args.text_layers)
    image_seq_len = (cfg.vision_config.image_size // cfg.vision_config.patch_size) ** 2 // cfg.scale_factor**2
    improc = SmolVLMImageProcessor(
        size={"longest_edge": 64},
        max_image_size={"longest_edge": 64},
        do_image_splitting=False,
        image_mean=[0.5] * 3,
        image_std=[0.5] * 3,
        video_sampling={"fps": 1, "max_frames": 4, "video_size": {"longest_edge": 64}},
    )
    proc = SmolVLMProcessor(image_processor=improc, tokenizer=tok, image_seq_len=image_seq_len)
    cfg.save_pretrained(args.out)
    proc.save_pretrained(args.out)

    # Round-trip through the Auto* loaders, as lerobot does.
    p2 = AutoProcessor.from_pretrained(args.out)
    c2 = AutoConfig.from_pretrained(args.out)
    t2 = AutoTokenizer.from_pretrained(args.out)
    assert p2.tokenizer.fake_image_token_id == t2.convert_tokens_to_ids("<fake_token_around_image>")
    print(
        "vocab",
        len(t2),
        "image_seq_len",
        p2.image_seq_len,
        "fake",
        p2.tokenizer.fake_image_token_id,
        "global",
        p2.tokenizer.global_image_token_id,
        "pad",
        t2.pad_token_id,
    )
    for s in ["pick up the black bowl and place it on the plate\n", "open the drawer\n"]:
        ids = t2(s)["input_ids"]
        print(repr(s), len(ids), ids, t2.convert_ids_to_tokens(ids))
    print(type(c2).__name__, c2.text_config.num_hidden_layers, c2.text_config.torch_dtype)


if __name__ == "__main__":
    main()
