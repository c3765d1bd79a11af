"""The hub ids a GPU user types resolve through huggingface_hub's own cache layout, offline:

    python train.py --backbone pi0 --dataset=HuggingFaceVLA/libero  # lerobot/pi0, its tokenizer
    python eval_libero.py --policy=<the run's checkpoint>            # google/paligemma-3b-pt-224

Every name is served from a fake cache (HF_HUB_CACHE/<models|datasets>--owner--name/snapshots/<rev>/,
refs/main) holding tiny stand-ins: lerobot 0.3.2's own tiny pi0 (tests/fixtures/pi0_lerobot/ckpt, its
tokenizer) and a dataset this test writes. The only patch: lerobot 0.3.x hard-codes pi0's sizes, so the
training process is told the fixture's (pi0.published_vlm_config); the evaluation reads our checkpoint alone.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from data.writer import write_dataset
from test_data import make_episodes

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "pi0_lerobot"
REV = "0123456789abcdef0123456789abcdef01234567"


def cache_repo(cache: Path, repo_id: str, files: Path, kind: str = "models") -> None:
    """Put `files` where huggingface_hub's snapshot_download finds repo_id offline."""
    base = cache / f"{kind}--{repo_id.replace('/', '--')}"
    shutil.copytree(files, base / "snapshots" / REV)
    (base / "refs").mkdir()
    (base / "refs" / "main").write_text(REV)


def test_pi0_trains_and_evaluates_from_hub_ids(tmp_path):
    pytest.importorskip("libero.libero")
    cache = tmp_path / "hub"
    cache_repo(cache, "lerobot/pi0", FIXTURE / "ckpt")
    cache_repo(cache, "google/paligemma-3b-pt-224", FIXTURE / "tokenizer")
    episodes = make_episodes(lengths=(30, 20), tasks=("pick up the bowl", "open it"))
    data = write_dataset(tmp_path / "data", episodes)
    cache_repo(cache, "HuggingFaceVLA/libero", data, kind="datasets")
    env = {**os.environ, "HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    sizes = FIXTURE / "sizes.json"
    train = (
        "import json, runpy, sys, pi0; "
        f"pi0.published_vlm_config = lambda: json.load(open({str(sizes)!r})); "
        "sys.argv = sys.argv[1:]; runpy.run_path('train.py', run_name='__main__')"
    )
    argv = ["--backbone=pi0", "--dataset=HuggingFaceVLA/libero", "--num-experts=2", "--steps=2"]
    argv += ["--batch-size=2", "--log-every=1", "--val-every=0", f"--out-dir={tmp_path}", "--run-name=run"]
    p = subprocess.run(
        [sys.executable, "-c", train, "train.py", *argv], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert "loaded 88/88 tensors" in p.stdout and "step 00001/2" in p.stdout
    saved = json.loads((tmp_path / "run" / "train_config.json").read_text())
    assert saved["init_from"] == "lerobot/pi0" and saved["dataset"] == "HuggingFaceVLA/libero"
    cmd = [sys.executable, "eval_libero.py", f"--policy={tmp_path / 'run' / 'ckpt'}", "--suite=libero_10"]
    cmd += ["--tasks=0", "--trials=1", "--max-steps=4", "--n-action-steps=2", "--workers=0"]
    p = subprocess.run(
        cmd + [f"--out-dir={tmp_path}", "--name=ev"], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    header, episode = map(json.loads, (tmp_path / "ev.jsonl").read_text().splitlines())
    assert header["protocol"]["backbone"] == "pi0" and header["protocol"]["num_experts"] == 2
    assert episode["error"] is None and episode["steps"] == 4
