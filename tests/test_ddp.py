"""DDP (torchrun, gloo on the CPU): two ranks with batch B train exactly as one process with batch 2B."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from data.writer import write_dataset
from test_data import make_episodes

ROOT = Path(__file__).resolve().parents[1]
# MoE with the router trained through L_FM alone: L_LB is computed per rank under DDP (as Switch does
# per device), so it is the one term that differs from a single process by design.
ARGS = [
    "train.py",
    "--backbone",
    "smolvla-tiny",
    "--num-experts=4",
    "--lb-coef=0",
    "--steps=3",
    "--lr=1e-3",
    "--warmup-steps=1",
    "--log-every=1",
    "--val-every=0",
    "--save-every=1000",
    "--seed=3",
]


def run(cmd, run_dir: Path):
    p = subprocess.run(
        [*cmd, f"--out-dir={run_dir.parent}", f"--run-name={run_dir.name}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return [r for r in map(json.loads, (run_dir / "log.jsonl").read_text().splitlines()) if "fm_loss" in r]


def test_two_ranks_equal_one_process_with_the_doubled_batch(tmp_path):
    # episodes of 30/20/25 frames and 50-step chunks: the ranks see different numbers of padded steps
    ds = write_dataset(tmp_path / "ds", make_episodes(lengths=(30, 20, 25)))
    one = run([sys.executable, *ARGS, f"--dataset={ds}", "--batch-size=4"], tmp_path / "one")
    two = run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc_per_node=2",
            *ARGS,
            f"--dataset={ds}",
            "--batch-size=2",
        ],
        tmp_path / "two",
    )
    assert [r["step"] for r in two] == [0, 1, 2]
    for a, b in zip(one, two):
        assert b["fm_loss"] == pytest.approx(a["fm_loss"], rel=1e-5), (a, b)
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-4), (a, b)
        for k in ("experts_used", "route_entropy", "max_share"):  # routing stats over both ranks' decisions
            assert b[k] == pytest.approx(a[k], abs=1e-6), (k, a, b)
    wa, wb = (load_file(tmp_path / n / "ckpt" / "model.safetensors") for n in ("one", "two"))
    assert wa.keys() == wb.keys()
    # Adam amplifies fp32 reduction-order rounding; the weights move ~3e-3 in these 3 steps
    assert max((wa[k] - wb[k]).abs().max().item() for k in wa) < 3e-5


def test_a_non_finite_loss_stops_every_rank_with_the_message(tmp_path):
    # lr 1e30 sends the weights to inf after one step; every rank sees the same all-reduced loss, stops there,
    # and leaves through the same teardown as a finished run (which once deadlocked at exit, 1 run in ~20)
    ds = write_dataset(tmp_path / "ds", make_episodes(lengths=(30, 20)))
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        *ARGS,
        "--lr=1e30",
        f"--dataset={ds}",
        "--batch-size=2",
        f"--out-dir={tmp_path}",
        "--run-name=nan",
    ]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode != 0
    assert (p.stdout + p.stderr).count("step 1: non-finite loss") == 2, p.stdout[-2000:] + p.stderr[-3000:]
    assert "No checkpoint was saved yet: rerun with a lower --lr" in p.stderr
