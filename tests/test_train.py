"""train.py as a user runs it (a subprocess) on tiny datasets the tests write: it learns, resumes
exactly, and MoE and dense start from the same loss."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from data.writer import write_dataset
from test_data import make_episodes, write_v21

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--backbone", "smolvla-tiny", "--batch-size=4", "--log-every=1", "--val-every=0", "--seed=3"]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    eps = make_episodes(
        lengths=(30, 20, 25), tasks=("pick up the bowl", "open the drawer", "pick up the bowl")
    )
    return {"v3.0": write_dataset(root / "v30", eps), "v2.1": write_v21(root / "v21", eps)}


def train(run_dir: Path, *args):
    cmd = [
        sys.executable,
        "train.py",
        *TINY,
        f"--out-dir={run_dir.parent}",
        f"--run-name={run_dir.name}",
        *args,
    ]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return p.stdout


def records(run_dir: Path):
    return [r for r in map(json.loads, (run_dir / "log.jsonl").read_text().splitlines()) if "fm_loss" in r]


@pytest.mark.parametrize("layout", ["v3.0", "v2.1"])
def test_loss_goes_down_on_a_fixed_batch(tmp_path, datasets, layout):
    run = tmp_path / "fixed"
    out = train(
        run,
        f"--dataset={datasets[layout]}",
        "--num-experts=4",
        "--fixed-batch",
        "--steps=30",
        "--lr=2e-3",
        "--warmup-steps=3",
        "--save-every=1000",
    )
    recs = records(run)
    first = sum(r["fm_loss"] for r in recs[:3]) / 3
    last = sum(r["fm_loss"] for r in recs[-3:]) / 3
    assert last < 0.6 * first, (first, last)
    assert "experts" in out and {
        "experts_used",
        "route_entropy",
        "max_share",
        "grad_norm",
        "samples_per_s",
    } <= set(recs[0])
    assert (run / "ckpt" / "model.safetensors").is_file() and (run / "ckpt" / "train_state.pt").is_file()


def test_resume_matches_an_uninterrupted_run(tmp_path, datasets):
    # with gradient accumulation (the resumed data stream starts at micro-batch step * grad_accum) and
    # random-shift augmentation (its offsets come from the saved noise generator)
    common = [
        f"--dataset={datasets['v3.0']}",
        "--num-experts=4",
        "--top-k=2",
        "--steps=6",
        "--lr=1e-3",
        "--warmup-steps=2",
        "--save-every=3",
        "--keep-every=3",
        "--grad-accum=2",
        "--random-shift=0.1",
    ]
    train(tmp_path / "straight", *common)
    train(tmp_path / "unshifted", *common[:-1], "--stop-at=1")  # the augmentation changes what is trained on
    assert records(tmp_path / "unshifted")[0]["fm_loss"] != pytest.approx(
        records(tmp_path / "straight")[0]["fm_loss"]
    )
    train(tmp_path / "split", *common, "--stop-at=3")
    assert records(tmp_path / "split")[-1]["step"] == 2
    train(tmp_path / "split", "--resume", str(tmp_path / "split"))
    a, b = records(tmp_path / "straight"), records(tmp_path / "split")
    assert [r["step"] for r in b] == list(range(6))
    for ra, rb in zip(a, b):  # the same batches, noise and time; equal up to fp32 reduction order
        assert ra["fm_loss"] == pytest.approx(rb["fm_loss"], rel=1e-6) and ra["lr"] == rb["lr"]
    wa = load_file(tmp_path / "straight" / "ckpt" / "model.safetensors")
    wb = load_file(tmp_path / "split" / "ckpt" / "model.safetensors")
    assert wa.keys() == wb.keys()
    assert max((wa[k] - wb[k]).abs().max().item() for k in wa) < 1e-6
    # --keep-every: the policies of steps 3 and 6 kept for learning curves, the same in both runs
    for run in ("straight", "split"):
        assert sorted(p.name for p in (tmp_path / run / "snapshots").iterdir()) == [
            "step_000003",
            "step_000006",
        ]
    s3a, s3b = (
        load_file(tmp_path / r / "snapshots" / "step_000003" / "model.safetensors")
        for r in ("straight", "split")
    )
    assert all(s3a[k].equal(s3b[k]) for k in s3a) and not all(s3a[k].equal(wa[k]) for k in wa)
    s6 = load_file(tmp_path / "straight" / "snapshots" / "step_000006" / "model.safetensors")
    assert all(s6[k].equal(wa[k]) for k in wa)


def test_accumulating_two_copies_of_a_batch_gives_its_gradient(tmp_path, datasets):
    """--fixed-batch repeats one batch with the same noise and time in every micro-step, so 2 accumulated
    micro-steps must give exactly the 1-micro-step gradient (the loss is divided by grad_accum)."""
    common = [
        f"--dataset={datasets['v3.0']}",
        "--num-experts=4",
        "--fixed-batch",
        "--steps=2",
        "--save-every=1000",
    ]
    train(tmp_path / "one", *common, "--grad-accum=1")
    train(tmp_path / "two", *common, "--grad-accum=2")
    for r1, r2 in zip(records(tmp_path / "one"), records(tmp_path / "two"), strict=True):
        assert r2["grad_norm"] == pytest.approx(r1["grad_norm"], rel=1e-5)
        assert r2["fm_loss"] == pytest.approx(r1["fm_loss"], rel=1e-5)


def test_lr_warmup_and_cosine_by_hand():
    from train import TrainConfig, get_lr

    c = TrainConfig(lr=1e-3, min_lr=1e-5, warmup_steps=4, steps=14)
    assert get_lr(0, c) == pytest.approx(1e-3 / 4)  # the first step already moves: (0 + 1) / 4
    assert get_lr(3, c) == pytest.approx(1e-3)  # the last warmup step reaches the peak
    assert get_lr(4, c) == pytest.approx(1e-3)  # cosine starts at the peak
    assert get_lr(9, c) == pytest.approx((1e-3 + 1e-5) / 2)  # half way: cos(pi / 2) = 0
    last = 1e-5 + 0.5 * (1e-3 - 1e-5) * (1 + math.cos(math.pi * 9 / 10))  # step 13 of 14
    assert get_lr(13, c) == pytest.approx(last) and get_lr(14, c) == pytest.approx(1e-5)


def test_moe_and_dense_start_from_the_same_loss(tmp_path, datasets):
    common = [f"--dataset={datasets['v3.0']}", "--steps=1", "--save-every=1000"]
    train(tmp_path / "dense", *common, "--num-experts=0")
    train(tmp_path / "moe", *common, "--num-experts=8", "--top-k=2")
    dense, moe = records(tmp_path / "dense")[0], records(tmp_path / "moe")[0]
    assert abs(dense["fm_loss"] - moe["fm_loss"]) < 1e-6
    assert moe["lb_loss"] > 0 and dense["lb_loss"] == 0


def test_bad_dataset_and_options_are_clear_errors(tmp_path, datasets):
    p = subprocess.run(
        [
            sys.executable,
            "train.py",
            *TINY,
            "--dataset",
            str(tmp_path / "missing"),
            f"--out-dir={tmp_path / 'runs'}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert p.returncode != 0 and "is not a LeRobot dataset folder" in p.stderr
    assert (
        tmp_path / "runs" / "smolvla-tiny-moe16"
    ).is_dir()  # under the test's folder, not the repo's runs/
    p = subprocess.run(
        [sys.executable, "train.py", "--num-expert=3"], cwd=ROOT, capture_output=True, text=True
    )
    assert p.returncode != 0 and "unknown option --num_expert" in p.stderr
    p = subprocess.run([sys.executable, "train.py", "-h"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0 and "--lb-coef" in p.stdout and "Switch balancing loss" in p.stdout


def test_every_moe_option_reaches_the_policy_config():
    """train.py's MoE options are VLAConfig overrides from one list (lora_targets, router_hidden too)."""
    import cli
    import train as tr

    c = cli.parse(
        tr.TrainConfig,
        [
            "--backbone=smolvla-tiny",
            "--init-from=",
            "--num-experts=3",
            "--top-k=2",
            "--lora-rank=4",
            "--lora-alpha=8",
            "--lora-targets=gate,up",
            "--router-hidden=32",
            "--router-sees-action",
            "--router-input=state",
            "--lb-coef=0.1",
            "--z-coef=0.01",
            "--delta-action-dims=6",
        ],
    )
    policy = tr.build(c, {"observation.state": {"shape": [8]}, "action": {"shape": [7]}})
    want = dict(
        num_experts=3,
        top_k=2,
        lora_rank=4,
        lora_alpha=8.0,
        lora_targets=("gate", "up"),
        router_hidden=32,
        router_sees_action=True,
        router_input="state",
        lb_coef=0.1,
        z_coef=0.01,
        delta_action_dims=6,
    )
    assert {k: getattr(policy.config, k) for k in tr.MODEL_OPTIONS} == want
    assert policy.router.mlp[0].out_features == 32 and not hasattr(
        policy.backbone.expert.layers[0].mlp, "lora_A_down"
    )
    assert "LoRA scale alpha / r" in cli.usage(tr.TrainConfig, None)  # -h text from the fields' comments


def test_train_config_moe_fields_match_the_model_config():
    """TrainConfig writes the MoE fields out; they must stay VLAConfig's, with its defaults but E = 16."""
    import dataclasses

    import train as tr
    from backbone import VLAConfig

    model = {f.name: (f.type, f.default) for f in dataclasses.fields(VLAConfig)}
    train = {f.name: (f.type, f.default) for f in dataclasses.fields(tr.TrainConfig)}
    assert {k: train[k] for k in tr.MODEL_OPTIONS} == {
        k: model[k] if k != "num_experts" else (int, 16) for k in tr.MODEL_OPTIONS
    }


# ---- a run folder has one owner; a signal stops a run checkpointed -----------------------------------------
def run_cmd(run_dir: Path, dataset, *args):
    return [
        sys.executable,
        "train.py",
        *TINY,
        f"--dataset={dataset}",
        "--num-experts=2",
        "--batch-size=2",
        f"--out-dir={run_dir.parent}",
        f"--run-name={run_dir.name}",
        *args,
    ]


def wait_for(cond, proc, what, timeout=300):
    import time

    t0 = time.time()
    while not cond():
        assert proc.poll() is None, f"the run ended before {what}: " + proc.communicate()[0][-3000:]
        assert time.time() - t0 < timeout, f"no {what} after {timeout} s"
        time.sleep(0.05)


def test_two_trainings_on_one_folder_one_runs_and_a_killed_owner_leaves_a_lock_resume_takes(
    tmp_path, datasets
):
    """The second training (and a --resume) on a folder in use are refused with the owner's PID, before they
    touch it; kill -9 leaves run.lock behind, held by no one, and --resume takes the run over."""
    import signal
    from fileio import marker

    run = tmp_path / "run"
    owner = subprocess.Popen(
        run_cmd(run, datasets["v3.0"], "--steps=100000", "--save-every=1"),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        wait_for(lambda: marker(run / "ckpt") is not None, owner, "a first checkpoint")
        rivals = [
            subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for cmd in (
                run_cmd(run, datasets["v3.0"], "--steps=40", "--seed=4"),
                [sys.executable, "train.py", "--resume", str(run)],
            )
        ]
        for rival in rivals:
            out, err = rival.communicate(timeout=300)
            assert rival.returncode != 0 and f"in use by another process (PID {owner.pid}" in err, out + err
            assert "step 0" not in out and "resumed" not in out, out  # refused before training or resuming
        assert owner.poll() is None  # the owner ran on, untouched
        wait_for(lambda: (marker(run / "ckpt") or {}).get("step", 0) >= 2, owner, "a second checkpoint")
    finally:
        owner.send_signal(signal.SIGKILL)
        owner.wait()
    assert (run / "run.lock").read_text().strip() == str(owner.pid)  # the dead owner's lock file is left
    step = json.loads((run / "ckpt" / "COMPLETE").read_text())["step"]
    out = subprocess.run(
        [sys.executable, "train.py", "--resume", str(run), f"--stop-at={step + 1}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0 and f"resumed {run} at step {step}" in out.stdout, (
        out.stdout[-2000:] + out.stderr[-2000:]
    )
    assert marker(run / "ckpt")["step"] == step + 1


@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_stop_signal_saves_a_checkpoint_and_exits_128_plus_the_signal(tmp_path, datasets, sig, code):
    """Ctrl-C (SIGINT) and a scheduler's preemption (SIGTERM) stop after the current step, checkpointed, with
    the shell's exit code; no traceback; --resume continues from that step."""
    import signal
    from fileio import marker

    run = tmp_path / "run"
    p = subprocess.Popen(
        run_cmd(run, datasets["v3.0"], "--steps=100000", "--save-every=1000"),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for(
            lambda: (run / "log.jsonl").is_file() and (run / "log.jsonl").stat().st_size > 0, p, "a step"
        )
        p.send_signal(getattr(signal, sig))
        out, err = p.communicate(timeout=300)
    finally:
        p.kill()
    assert p.returncode == code, out[-2000:] + err[-2000:]
    assert (
        "Traceback" not in err and f"({sig}), checkpointed; continue with: python train.py --resume" in out
    ), err
    done = int(out.split("stopped at step ")[1].split()[0])
    assert done >= 1 and marker(run / "ckpt")["step"] == done


def test_every_command_line_option_has_its_help_text():
    """-h reads each field's comment from the source; a field whose comment the formatter moved (or that has
    none) would print an empty help line."""
    import dataclasses

    import cli
    import eval_libero
    import train
    from analysis.alignment import AlignConfig
    from bench.eval_workers import WorkersConfig
    from bench.pi0_chunk import Pi0ChunkConfig
    from bench.speed import BenchConfig
    from experiments.recipe import RecipeConfig
    from sim.demos import DemoConfig

    for cls in (
        train.TrainConfig,
        eval_libero.EvalConfig,
        AlignConfig,
        BenchConfig,
        WorkersConfig,
        Pi0ChunkConfig,
        RecipeConfig,
        DemoConfig,
    ):
        help_text = cli.field_comments(cls)
        assert [f.name for f in dataclasses.fields(cls) if not help_text.get(f.name)] == [], cls.__name__
