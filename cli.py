"""Command-line options: `--key=value` overrides for a dataclass config (nanoGPT's configurator, without
exec).

    cfg = parse(TrainConfig, sys.argv[1:], presets={"smolvla-tiny": {...}}, doc=__doc__)

Accepted: `--key=value`, `--key value`, dashes or underscores (`--num-experts 16`), bare `--flag` for a
bool. A preset (from `--backbone NAME` when presets are given) is applied first, then the overrides.
Unknown keys are errors; every override is printed; `-h` lists every field with its comment.
"""

import ast
import dataclasses
import inspect
import io
import os
import sys
import textwrap
import tokenize


def field_comments(cls) -> dict:
    """The `# comment` on each field's lines in the dataclass source (its bases' too): the -h text, as tyro
    reads it. A field the formatter wrapped, `x: int = (\n    default  # comment\n)`, keeps its comment."""
    names, out = {f.name for f in dataclasses.fields(cls)}, {}
    for klass in reversed(cls.__mro__[:-1]):
        source = textwrap.dedent(inspect.getsource(klass))
        comments = {
            t.start[0]: t.string.lstrip("#").strip()
            for t in tokenize.generate_tokens(io.StringIO(source).readline)
            if t.type == tokenize.COMMENT
        }
        for node in ast.parse(source).body[0].body:
            if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", None) in names:
                text = [comments[i] for i in range(node.lineno, node.end_lineno + 1) if i in comments]
                if text:
                    out[node.target.id] = " ".join(text)
    return out


def convert(text: str, default):
    """Parse text to the type of the default value (tuples from comma lists, bools from words)."""
    if isinstance(default, bool):
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"expected true/false, got {text!r}")
    if isinstance(default, tuple):
        return tuple(convert(t, default[0]) if default else t for t in text.split(",") if t)
    if isinstance(default, int):
        return int(text)
    if isinstance(default, float):
        return float(text)
    if default is None:
        try:
            return ast.literal_eval(text)
        except (ValueError, SyntaxError):
            return text
    return text


def usage(cls, doc: str | None) -> str:
    comments = field_comments(cls)
    lines = [doc.strip(), ""] if doc else []
    lines.append("options (--key=value):")
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        lines.append(f"  --{f.name.replace('_', '-'):<24} {comments.get(f.name, '')} [default: {default!r}]")
    return "\n".join(lines)


def parse(cls, argv, presets: dict | None = None, doc: str | None = None, preset_key: str = "backbone"):
    """-> the config: field defaults, then the preset, then the command line."""
    if any(a in ("-h", "--help") for a in argv):
        print(usage(cls, doc))
        sys.exit(0)
    overrides, defaults = parse_overrides(cls, argv)
    values = dict(defaults)
    if presets is not None:
        name = overrides.get(preset_key, defaults[preset_key])
        if name not in presets:
            raise SystemExit(f"unknown --{preset_key} {name!r}; choose from {sorted(presets)}")
        values.update(presets[name])
    values.update(overrides)
    for key, value in overrides.items():
        print(f"override: {key} = {value!r}")
    return cls(**values)


def parse_overrides(cls, argv) -> tuple[dict, dict]:
    """-> ({field: value given on the command line}, {field: default})."""
    defaults = {
        f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
        for f in dataclasses.fields(cls)
    }
    overrides, i = {}, 0
    while i < len(argv):
        arg = argv[i]
        if not arg.startswith("--"):
            raise SystemExit(f"unexpected argument {arg!r}: options look like --key=value (see -h)")
        key, eq, value = arg[2:].partition("=")
        key = key.replace("-", "_")
        if key not in defaults:
            close = [k for k in defaults if key in k or k in key]
            raise SystemExit(
                f"unknown option --{key}" + (f"; did you mean {close}?" if close else "") + " (see -h)"
            )
        if not eq:  # `--key value`, or a bare `--flag` for a bool
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if isinstance(defaults[key], bool) and (nxt is None or nxt.startswith("--")):
                value = "true"
            elif nxt is None:
                raise SystemExit(f"--{key} needs a value")
            else:
                value, i = nxt, i + 1
        try:
            overrides[key] = convert(value, defaults[key])
        except ValueError as e:
            raise SystemExit(f"--{key}={value}: {e}")
        i += 1
    return overrides, defaults


def parse_ids(spec: str, n: int | None = None) -> list[int]:
    """ "all" | "3" | "0,3" | "2-5" (inclusive) -> sorted ids; n bounds them (and gives "all")."""
    if spec == "all":
        return list(range(n))
    ids = set()
    for part in filter(None, str(spec).split(",")):
        lo, _, hi = part.partition("-")
        try:
            lo, hi = int(lo), int(hi or lo)
        except ValueError:
            raise SystemExit(
                f"{spec!r}: ids look like 3, 0,3 or 2-5 (inclusive){' or all' if n else ''}"
            ) from None
        if hi < lo:
            raise SystemExit(f"{spec!r}: the range {part} is empty; a range runs low-high, e.g. {hi}-{lo}")
        ids.update(range(lo, hi + 1))
    if n is not None and any(i < 0 or i >= n for i in ids):
        raise SystemExit(f"ids {sorted(ids)} out of range: this suite has tasks 0..{n - 1}")
    return sorted(ids)


def parse_map(text: str, flag: str) -> dict:
    """ "a=b,c=d" -> {"a": "b", "c": "d"} (e.g. --rename-map: {dataset camera: policy camera}); "" -> {}."""
    out = {}
    for part in filter(None, text.split(",")):
        key, eq, value = part.partition("=")
        if not eq or not key or not value or key in out:
            raise SystemExit(
                f"--{flag}={text}: pairs like DATASET_KEY=POLICY_KEY, comma-separated, each key once "
                f"(e.g. --{flag}=observation.images.top=observation.images.image)"
            )
        out[key] = value
    return out


def pick_device(name: str = "auto") -> str:
    """ "auto" = cuda > mps > cpu; "cuda" (or auto's) gets this process's index (LOCAL_RANK under torchrun:
    torch.cuda.set_device needs one); any other name as given."""
    import torch

    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        return f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    if name != "auto":
        return name
    return "mps" if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available() else "cpu"


DTYPES = ("auto", "fp32", "bf16")


def autocast(device: str, dtype: str = "auto"):
    """--dtype: "bf16" = bf16 autocast on any device (CPUs with AVX512-BF16/AMX run it 1.4-2x faster; weights
    stay fp32 for the optimiser), "fp32" = none, "auto" = bf16 on CUDA, fp32 elsewhere."""
    import contextlib

    import torch

    if dtype not in DTYPES:
        raise SystemExit(f"--dtype={dtype}: choose one of {DTYPES}")
    if dtype == "bf16" or (dtype == "auto" and device.startswith("cuda")):
        return torch.autocast(device.split(":")[0], dtype=torch.bfloat16)
    return contextlib.nullcontext()
