"""The tools researchers already use: a short training logs to wandb (offline) and TensorBoard under the
log line's names, and every checkpoint carries a hub model card (hub/model_card.py) whose fields are read
back. The lerobot export is tests/test_lerobot_export.py."""

import glob
import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from conftest import require
from data.writer import write_dataset
from test_data import make_episodes

ROOT = Path(__file__).resolve().parents[1]
LOG_LINE_KEYS = {
    "loss",
    "fm_loss",
    "lb_loss",
    "lr",
    "grad_norm",
    "dt_ms",
    "samples_per_s",
    "experts_used",
    "route_entropy",
    "max_share",
}


def read_wandb_history(run_dir: Path) -> list:
    """The history rows ({key: value}) of the one offline wandb run under run_dir, read from its
    run-*.wandb file: wandb's LevelDB-log framing (a 7-byte file header, 32 KiB blocks, records
    split into FULL / FIRST / MIDDLE / LAST pieces) around protobuf Records."""
    from wandb.proto import wandb_internal_pb2 as pb

    files = glob.glob(str(run_dir / "wandb" / "offline-run-*" / "run-*.wandb"))
    assert len(files) == 1, files
    data, pos, block, piece, rows = Path(files[0]).read_bytes(), 7, 32768, b"", []
    assert data[:4] == b":W&B"
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a record header is zero padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        if kind == 0:
            break
        piece += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):  # FULL or LAST: a whole record
            rec = pb.Record()
            rec.ParseFromString(piece)
            piece = b""
            if rec.WhichOneof("record_type") == "history":
                rows.append(
                    {
                        item.key or "/".join(item.nested_key): json.loads(item.value_json)
                        for item in rec.history.item
                    }
                )
    return rows


@pytest.fixture(scope="module")
def tracked_run(tmp_path_factory):
    """6 smolvla-tiny MoE steps, validation at 3 and 6, wandb offline and TensorBoard on."""
    root = tmp_path_factory.mktemp("eco")
    data = write_dataset(root / "data", make_episodes(lengths=(30, 20, 25)))
    run = root / "runs" / "tracked"
    cmd = [
        sys.executable,
        "train.py",
        "--backbone",
        "smolvla-tiny",
        "--batch-size=4",
        "--log-every=2",
        "--seed=3",
        f"--dataset={data}",
        "--num-experts=4",
        "--steps=6",
        "--val-every=3",
        "--val-batches=1",
        "--val-fraction=0.3",
        "--save-every=3",
        "--wandb",
        "--tensorboard",
        f"--out-dir={run.parent}",
        f"--run-name={run.name}",
    ]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_DISABLE_GIT": "true"}
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return run, data


def log_records(run: Path):
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def test_offline_wandb_run_holds_the_log_lines_values_and_the_usage_histogram(tracked_run):
    require("wandb", "wandb")
    run, _ = tracked_run
    rows = read_wandb_history(run)
    logged = log_records(run)
    train_recs = [r for r in logged if "fm_loss" in r]
    val_recs = [r for r in logged if "val_fm_loss" in r]
    assert [r["step"] for r in train_recs] == [0, 2, 4, 5] and [r["step"] for r in val_recs] == [3, 6]
    by_step = {}
    for (
        row
    ) in rows:  # one history row per wandb step: the log line, and at validations the val loss + histogram
        by_step.setdefault(row["_step"], {}).update(row)
    for rec in train_recs:
        assert LOG_LINE_KEYS <= set(rec)
        assert {k: by_step[rec["step"]][k] for k in LOG_LINE_KEYS} == {k: rec[k] for k in LOG_LINE_KEYS}
    for rec in val_recs:
        got = by_step[rec["step"]]
        assert got["val_fm_loss"] == rec["val_fm_loss"]
        assert got["val_expert_usage/_type"] == "histogram" and got["val_expert_usage/bins"] == [
            0,
            1,
            2,
            3,
            4,
        ]
        assert sum(got["val_expert_usage/values"]) == 4  # one val batch of 4 samples, top-1


def test_tensorboard_events_hold_the_same_names(tracked_run):
    require("tensorboard", "tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run, _ = tracked_run
    acc = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0, "histograms": 0})
    acc.Reload()
    assert LOG_LINE_KEYS | {"val_fm_loss"} <= set(acc.Tags()["scalars"])
    assert "val_expert_usage" in acc.Tags()["histograms"]
    recs = [r for r in log_records(run) if "fm_loss" in r]
    assert [(e.step, e.value) for e in acc.Scalars("fm_loss")] == [
        (r["step"], pytest.approx(r["fm_loss"], rel=1e-6)) for r in recs
    ]  # float32 in the event file


def parse_card(path: Path):
    text = path.read_text()
    assert text.startswith("---\n")
    front, body = text[4:].split("\n---\n", 1)
    return yaml.safe_load(front), body


def test_each_checkpoint_carries_a_model_card_from_what_training_knows(tracked_run):
    from checkpoint import FORMAT
    from policy import VLAPolicy

    run, data = tracked_run
    split = json.loads((run / "split.json").read_text())
    last = [r for r in log_records(run) if "fm_loss" in r][-1]
    front, body = parse_card(run / "ckpt" / "README.md")
    assert front["library_name"] == "vla-moe" and {"smolvla", "mixture-of-experts", "robotics"} <= set(
        front["tags"]
    )
    assert (
        "datasets" not in front and "license" not in front
    )  # a local dataset and a random start: nothing to name
    assert f"`{split['fingerprint']}`" in body and f"`{data}`" in body and "- steps: 6 of 6" in body
    assert f"- final fm_loss: {last['fm_loss']:.4g}" in body
    val = [r for r in log_records(run) if "val_fm_loss" in r][-1]["val_fm_loss"]
    assert f"- final val_fm_loss: {val:.4g}" in body
    assert "| num_experts | `4` |" in body and "No evaluation yet." in body
    meta = json.loads((run / "ckpt" / "config.json").read_text())
    assert meta["format"] == FORMAT and {"vla-moe", "torch", "transformers"} <= set(meta["written_by"])
    assert meta["written_by"]["vla-moe"] in body  # the version stamp, in the card too
    VLAPolicy.from_pretrained(str(run / "ckpt"))  # the card changes nothing the loader reads


def test_front_matter_names_a_hub_dataset_base_and_its_licence():
    from hub import model_card

    meta = {
        "config": {"backbone": "smolvla", "num_experts": 0, "top_k": 1},
        "init_from": "lerobot/smolvla_base",
    }
    front, body = parse_card_text(
        model_card.render(
            meta,
            {
                "dataset": "HuggingFaceVLA/libero",
                "fingerprint": "ab",
                "step": 10,
                "steps": 10,
                "losses": {"fm_loss": 0.5},
            },
        )
    )
    assert front["datasets"] == ["HuggingFaceVLA/libero"] and front["base_model"] == "lerobot/smolvla_base"
    assert front["license"] == "apache-2.0" and "dense" in front["tags"]
    assert "the frozen weights load from `lerobot/smolvla_base`" in body


def parse_card_text(text: str):
    front, body = text[4:].split("\n---\n", 1)
    return yaml.safe_load(front), body


def test_an_evaluation_adds_its_success_table_to_the_card(tracked_run, tmp_path):
    import shutil
    from hub import model_card
    from analysis.analyze import success_table
    from policy import VLAPolicy

    run, _ = tracked_run
    ckpt = tmp_path / "ckpt"
    shutil.copytree(run / "ckpt", ckpt)
    episodes = [
        {
            "type": "episode",
            "suite": "libero_10",
            "task_id": t,
            "trial": i,
            "variant": "free",
            "success": s,
            "error": None,
            "steps": 5,
            "chunks": [],
        }
        for t, i, s in [(0, 0, True), (0, 1, False), (1, 0, True)]
    ]
    header = {"type": "header", "protocol": {"policy": str(ckpt), "num_experts": 4, "top_k": 1}}
    model_card.add_evaluation(ckpt, success_table([(header, episodes)]), "outputs/eval/x.jsonl")
    _, body = parse_card(ckpt / "README.md")
    assert "| libero_10 | T0 | 50.0 (1/2) |" in body and "| libero_10 | T1 | 100.0 (1/1) |" in body
    assert "No evaluation yet." not in body and "- steps: 6 of 6" in body  # the rest of the card kept
    model_card.add_evaluation(ckpt, "| a second table |", "y.jsonl")  # a re-evaluation replaces the table
    _, body = parse_card(ckpt / "README.md")
    assert "| a second table |" in body and "T0 | 50.0" not in body
    VLAPolicy.from_pretrained(str(ckpt))


def test_eval_report_logs_success_per_task_the_frequency_figure_and_fills_the_card(
    tracked_run, tmp_path, monkeypatch
):
    """eval_libero.report on a results file written here (no simulator): what --wandb / --tensorboard /
    --update-card do after an evaluation."""
    require("wandb", "wandb")
    import shutil
    import eval_libero

    run, _ = tracked_run
    ckpt = tmp_path / "ckpt"
    shutil.copytree(run / "ckpt", ckpt)
    chunks = lambda e: [{"chunk": c, "t": 10 * c, "forced": False, "expert": e} for c in range(3)]
    episodes = [
        {
            "type": "episode",
            "suite": "libero_10",
            "task_id": t,
            "trial": i,
            "variant": "free",
            "success": s,
            "error": None,
            "steps": 30,
            "chunks": chunks(e),
        }
        for t, i, s, e in [(0, 0, True, 1), (0, 1, False, 1), (2, 0, True, 3)]
    ]
    header = {"type": "header", "protocol": {"policy": str(ckpt), "num_experts": 4, "top_k": 1}}
    results = tmp_path / "eval" / "r.jsonl"
    results.parent.mkdir()
    results.write_text("\n".join(json.dumps(r) for r in [header, *episodes]) + "\n")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    cfg = eval_libero.EvalConfig(policy=str(ckpt), out_dir=str(results.parent), wandb=True, update_card=True)
    eval_libero.report(cfg, str(results), "r")
    rows = read_wandb_history(results.parent / "r_tracking")
    got = {k: v for row in rows for k, v in row.items()}
    assert got["success/libero_10/T0"] == 0.5 and got["success/libero_10/T2"] == 1.0
    assert got["success/mean"] == pytest.approx(2 / 3) and got["expert_frequency/_type"] == "image-file"
    assert (results.parent / "r_expert_frequency.png").stat().st_size > 1000
    _, body = parse_card(ckpt / "README.md")
    assert "| libero_10 | T0 | 50.0 (1/2) |" in body and str(results) in body


def test_a_trained_run_exports_to_lerobot_with_one_expert_merged(tracked_run, tmp_path, capsys):
    """The run folder itself is the command's input (its newest complete ckpt); MoE needs --expert."""
    from hub import lerobot_export
    from safetensors.torch import load_file

    run, _ = tracked_run
    with pytest.raises(SystemExit, match="pass --expert=E"):
        lerobot_export.main(["export", "--to", "lerobot", str(run), str(tmp_path / "out")])
    lerobot_export.main(["export", "--to", "lerobot", str(run), str(tmp_path / "out"), "--expert=1"])
    assert "expert 1 merged into the base FFN" in capsys.readouterr().out
    cfg = json.loads((tmp_path / "out" / "config.json").read_text())
    assert cfg["type"] == "smolvla" and cfg["vlm_model_name"] == str((tmp_path / "out" / "vlm").resolve())
    stats = load_file(tmp_path / "out" / "model.safetensors")[
        "normalize_inputs.buffer_observation_state.mean"
    ]
    trained = load_file(run / "ckpt" / "model.safetensors")["state_mean"]  # the dataset's stats, as trained
    assert torch.equal(stats, trained) and stats.abs().sum() > 0
