"""Write the lerobot 0.3.2 reference that tests/test_parity_lerobot.py checks in every CI run.

Run from the repository root with the lerobot venv's Python (tests/lerobot_ref/README.md):
    HF_HUB_OFFLINE=1 /path/to/lerobot-venv/bin/python tests/lerobot_ref/make_fixture.py [--out DIR]
DIR (default tests/fixtures/smolvla_lerobot) gets:
  vlm/                       the tiny SmolVLM config + tokenizer (build_tiny_smolvlm.py)
  ckpt/                      config.json + model.safetensors as lerobot's SmolVLAPolicy.save_pretrained
                             wrote them
  ref_<H>x<W>.safetensors    make_reference.py --fixture, the second camera H x W (a square and a padded one)
  fixture.json               the task strings, the commands that made it, the versions
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

from safetensors import safe_open

HERE = Path(__file__).resolve().parent
LAYOUTS = ("256x256", "192x256")  # the second camera; 192x256 is non-square, so resize-with-pad pads it


def run(script: str, *args, cwd: Path):
    cmd = [sys.executable, str(HERE / script), *map(str, args)]
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
    return f"python tests/lerobot_ref/{script} {' '.join(map(str, args))}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=HERE.parent / "fixtures" / "smolvla_lerobot")
    out = ap.parse_args().out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    # relative paths, run inside `out`, so ckpt/config.json names "vlm" and not this machine's folders
    cmds = [run("build_tiny_smolvlm.py", "--out", "vlm", cwd=out)]
    cmds.append(
        run("build_tiny_smolvla.py", "--vlm", "vlm", "--out", "ckpt", "--keys-out", "keys.txt", cwd=out)
    )
    (out / "keys.txt").unlink()  # the key list is for reading by hand, not part of the fixture
    meta = {}
    for hw in LAYOUTS:
        cmds.append(
            run(
                "make_reference.py",
                "--ckpt",
                "ckpt",
                "--out",
                f"ref_{hw}.safetensors",
                "--image2-hw",
                hw,
                "--fixture",
                cwd=out,
            )
        )
        meta[hw] = safe_open(out / f"ref_{hw}.safetensors", "pt").metadata()
    first = meta[LAYOUTS[0]]
    info = {
        "tasks": json.loads(first["tasks"]),
        "layouts": list(LAYOUTS),
        "made_by": f"python tests/lerobot_ref/make_fixture.py (cwd {out.name}/): " + " && ".join(cmds),
        "versions": {k: first[k] for k in ("lerobot", "transformers", "torch")},
        "lerobot_self_checks": {
            hw: {k: v for k, v in m.items() if k.startswith("check_")} for hw, m in meta.items()
        },
        "bytes": {
            str(p.relative_to(out)): p.stat().st_size
            for p in sorted(out.rglob("*"))
            if p.is_file() and p.name != "fixture.json"
        },
    }
    (out / "fixture.json").write_text(json.dumps(info, indent=1) + "\n")
    print(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
