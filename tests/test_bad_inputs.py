"""Every bad input a user can give gets a clear error (the file or flag, what is wrong, what to do), and
invalid numbers are refused before any work starts. One parametrised case per input; docs/errors.md
lists them with their messages. All in-process and fast: no training step runs.
(Read-only filesystems take the same path as an output folder under a file; as root, the one the tests
run as here, chmod cannot make a folder read-only, so that case is checked by hand.)"""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from analysis import analyze
from sim import demos
import eval_libero as ev
import train
from checkpoint import save_policy
from conftest import make_batch
from data.lerobot_dataset import DatasetError, LeRobotDataset
from data.writer import write_dataset
from policy import VLAPolicy
from test_data import make_episodes


@pytest.fixture(autouse=True)
def keep_torch_state():  # train.main sets threads and seeds; leave the test process as it was
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    yield
    torch.set_num_threads(threads)
    torch.set_rng_state(rng)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "demos", make_episodes(lengths=(8, 6)))


def run_train(*args):
    return train.main(["--backbone", "smolvla-tiny", *args])


# ---- 5. training flags: refused before the dataset or the model is touched -------------------------------
TRAIN_FLAGS = [
    ("--grad-accum=0", "--grad-accum=0 must be >= 1"),
    ("--val-fraction=1.5", r"--val-fraction=1.5 must be in \[0, 1\)"),
    ("--num-experts=-2", "--num-experts=-2 must be >= 0"),
    ("--batch-size=0", "--batch-size=0 must be >= 1"),
    ("--save-every=0", "--save-every=0 must be >= 1"),
    ("--log-every=0", "--log-every=0 must be >= 1"),
    ("--steps=-5", "--steps=-5 must be >= 0"),
    ("--top-k=5", r"--top-k=5 must be in 1..num_experts \(4\)"),
    ("--train=vlm", "--train='vlm' must be expert, lora or all"),
    ("--device=tpu", "must be auto, cpu, cuda, cuda:N or mps"),
    ("--lr=0", "--lr=0.0 must be > 0"),
    (
        "--num-workers=2",
        "--num-workers=2 must be >= 0, and 0 with --cache-frames",
    ),  # tiny presets cache frames
    ("--keep-every=150", "--keep-every=150 must be a multiple of --save-every, or 0"),  # tiny save_every: 100
]
if not torch.cuda.is_available():  # with a GPU, --device=cuda is valid (and becomes cuda:0)
    TRAIN_FLAGS.append(("--device=cuda", "torch sees no CUDA GPU here"))


@pytest.mark.parametrize("flag,message", TRAIN_FLAGS, ids=[f for f, _ in TRAIN_FLAGS])
def test_bad_training_flags_are_refused_before_any_work(tmp_path, flag, message):
    with pytest.raises(SystemExit, match=message):
        run_train("--dataset=/nonexistent", "--num-experts=4", f"--out-dir={tmp_path}", flag)
    assert not any(tmp_path.iterdir())  # nothing written


def test_steps_0_and_a_missing_run_and_an_unwritable_out_dir(tmp_path, capsys):
    assert run_train("--steps=0") is None and "nothing to train" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no complete checkpoint there"):
        train.main(["--resume", str(tmp_path / "nope")])
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match="cannot write the run folder .*choose a writable --out-dir"):
        run_train(f"--out-dir={tmp_path / 'file'}", "--dataset=/nonexistent")


def test_smolvla_offline_names_the_offline_path(tmp_path):  # HF_HUB_OFFLINE=1 (conftest)
    with pytest.raises(
        SystemExit, match="(?s)HuggingFaceVLA/libero.*Offline\\?.*quickstart.sh.*smolvla-tiny"
    ):
        train.main(["--backbone", "smolvla", f"--out-dir={tmp_path}"])


# ---- 6, 7. corrupt and non-finite files: the message names the file --------------------------------------
def corrupt_copy(src, dst, rel, how):
    import shutil

    shutil.copytree(src, dst)
    path = dst / rel
    if how == "truncate":
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    elif how == "garbage":
        path.write_bytes(b"\x00garbage" * 10)
    elif how == "empty":
        path.write_bytes(b"")
    return dst, path


DATASET_FILES = [
    ("data/chunk-000/file-000.parquet", "truncate", "is not a readable parquet file"),
    ("data/chunk-000/file-000.parquet", "garbage", "is not a readable parquet file"),
    ("meta/tasks.parquet", "truncate", "is not a readable parquet file"),
    ("meta/info.json", "truncate", "info.json is not valid JSON"),
    ("meta/stats.json", "garbage", "stats.json is not valid JSON"),
]


@pytest.mark.parametrize("rel,how,message", DATASET_FILES, ids=[f"{r}-{h}" for r, h, _ in DATASET_FILES])
def test_corrupt_dataset_files_are_named(tmp_path, dataset, rel, how, message):
    root, path = corrupt_copy(dataset, tmp_path / "ds", rel, how)
    with pytest.raises(DatasetError, match=message) as e:
        LeRobotDataset(root).stats
    assert str(path) in str(e.value)


def test_nan_dataset_stats_are_named_not_missing(tmp_path, dataset):
    root, path = corrupt_copy(dataset, tmp_path / "ds", "meta/stats.json", "keep")
    stats = json.loads(path.read_text())
    stats["observation.state"]["std"][2] = float("nan")
    path.write_text(json.dumps(stats))
    with pytest.raises(SystemExit, match="observation.state stats of .* hold NaN or inf"):
        run_train(f"--dataset={root}", "--num-experts=2", f"--out-dir={tmp_path}", "--steps=1")


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    root = tmp_path_factory.mktemp("ck")
    moe = VLAPolicy.from_preset("smolvla-tiny", num_experts=2)
    save_policy(moe, root / "moe")
    save_policy(VLAPolicy.from_preset("smolvla-tiny", num_experts=0), root / "dense")
    return root


def edit_weights(folder, edit):
    sd = load_file(folder / "model.safetensors")
    save_file(edit(sd), folder / "model.safetensors")


CHECKPOINTS = [
    (
        "truncated",
        lambda f: corrupt_copy(f, f.with_name("x"), "model.safetensors", "truncate")[0],
        "model.safetensors is not a readable safetensors file",
    ),
    (
        "garbage",
        lambda f: corrupt_copy(f, f.with_name("x"), "model.safetensors", "garbage")[0],
        "model.safetensors is not a readable safetensors file",
    ),
    (
        "empty",
        lambda f: corrupt_copy(f, f.with_name("x"), "model.safetensors", "empty")[0],
        "model.safetensors is not a readable safetensors file",
    ),
    (
        "config.json",
        lambda f: corrupt_copy(f, f.with_name("x"), "config.json", "truncate")[0],
        "config.json is not valid JSON",
    ),
    (
        "no-router",
        lambda f: (
            edit_weights(f, lambda sd: {k: v for k, v in sd.items() if not k.startswith("router.")}) or f
        ),
        "this MoE checkpoint lacks 4 of its LoRA/router tensors",
    ),
    (
        "no-lora",
        lambda f: edit_weights(f, lambda sd: {k: v for k, v in sd.items() if ".lora_A_gate" not in k}) or f,
        "lacks 2 of its LoRA/router tensors",
    ),
    (
        "nan-weight",
        lambda f: (
            edit_weights(
                f,
                lambda sd: {
                    **sd,
                    "backbone.state_proj.weight": sd["backbone.state_proj.weight"] * float("nan"),
                },
            )
            or f
        ),
        r"1 tensors hold NaN or inf, e.g. \['backbone.state_proj.weight'\]",
    ),
]


@pytest.mark.parametrize("name,damage,message", CHECKPOINTS, ids=[c[0] for c in CHECKPOINTS])
def test_bad_checkpoints_are_named(tmp_path, saved, name, damage, message):
    import shutil

    folder = tmp_path / "moe"
    shutil.copytree(saved / "moe", folder)
    folder = damage(folder)
    with pytest.raises((ValueError, KeyError), match=message) as e:
        VLAPolicy.from_pretrained(str(folder))
    assert str(folder) in str(e.value)


def test_new_lora_router_tensors_only_from_a_dense_start(saved, capsys):
    moe = VLAPolicy.from_pretrained(str(saved / "dense"), num_experts=2)  # ours, dense: experts are new
    assert moe.router is not None and "new LoRA/router tensors initialised here" in capsys.readouterr().out
    VLAPolicy.from_pretrained(str(saved / "moe"))  # ours, MoE: holds them all
    assert "new LoRA/router" not in capsys.readouterr().out


# ---- 7, 8. policy calls ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def policy():
    return VLAPolicy.from_preset("smolvla-tiny", num_experts=2).eval()


def with_(key, value, B=2):
    batch = make_batch(B=B)
    batch[key] = value(batch) if callable(value) else value
    return batch


POLICY_CALLS = [
    (
        "nan-state",
        with_(
            "observation.state",
            lambda b: b["observation.state"].index_fill(1, torch.tensor([0]), float("nan")),
        ),
        {},
        "observation.state holds NaN or inf",
    ),
    (
        "inf-state",
        with_("observation.state", lambda b: b["observation.state"] * float("inf")),
        {},
        "observation.state holds NaN or inf",
    ),
    (
        "nan-image",
        with_("observation.images.image", lambda b: b["observation.images.image"] * float("nan")),
        {},
        r"observation.images.image has values outside \[0, 1\]",
    ),
    (
        "0-255-floats",
        with_("observation.images.image", lambda b: b["observation.images.image"] * 255),
        {},
        r"outside \[0, 1\] .*or uint8 0..255",
    ),
    (
        "int64-image",
        with_("observation.images.image", lambda b: (b["observation.images.image"] * 255).long()),
        {},
        "has dtype torch.int64",
    ),
    ("task-None", with_("task", None), {}, "task must be a list of B=2 instruction strings"),
    ("3-tasks", with_("task", ["a", "b", "c"]), {}, "3 task strings for 2 states"),
    (
        "batch-mismatch",
        with_("observation.images.image2", lambda b: b["observation.images.image2"][:1]),
        {},
        r"expected \(B=2, 3, H, W\)",
    ),
    (
        "num_steps=-1",
        make_batch(),
        {"num_steps": -1},
        "num_steps=-1: the Euler sampler needs an integer >= 1",
    ),
    (
        "list-state",
        with_("observation.state", object()),
        {},
        "observation.state must be a torch tensor or numpy array",
    ),
]


@pytest.mark.parametrize("name,batch,kw,message", POLICY_CALLS, ids=[c[0] for c in POLICY_CALLS])
def test_bad_policy_calls_say_what_is_wrong(policy, name, batch, kw, message):
    with pytest.raises((ValueError, TypeError), match=message):
        policy.sample_actions(batch, **kw)


TRAIN_BATCHES = [
    (
        "is_pad-shape",
        with_("action_is_pad", lambda b: b["action_is_pad"][:, :10]),
        r"action_is_pad has shape \(2, 10\), expected \(B, 50\) with B = 2",
    ),
    (
        "action-batch",
        with_("action", lambda b: b["action"][:1]),
        r"action has shape \(1, 50, 7\), expected \(B, 50, 7\) with B = 2",
    ),
    ("nan-action", with_("action", lambda b: b["action"] * float("nan")), "action holds NaN or inf"),
]


@pytest.mark.parametrize("name,batch,message", TRAIN_BATCHES, ids=[c[0] for c in TRAIN_BATCHES])
def test_bad_training_batches_say_what_is_wrong(policy, name, batch, message):
    with pytest.raises(ValueError, match=message):
        policy(batch)


def test_numpy_and_uint8_inputs_are_converted_as_documented(policy):
    batch = make_batch()
    noise = torch.randn(2, 50, 32, generator=torch.Generator().manual_seed(0))
    img8 = {
        k: (batch[k] * 255).round().to(torch.uint8)
        for k in ("observation.images.image", "observation.images.image2")
    }
    want, _ = policy.sample_actions({**batch, **{k: v.float() / 255 for k, v in img8.items()}}, noise=noise)
    got, _ = policy.sample_actions(
        {**batch, **img8, "observation.state": batch["observation.state"].numpy()}, noise=noise
    )
    torch.testing.assert_close(got, want, atol=0, rtol=0)


def test_nan_normalisation_stats_are_not_called_missing(policy):
    p = VLAPolicy.from_preset("smolvla-tiny", num_experts=0)
    p.state_std[3] = float("nan")
    with pytest.raises(RuntimeError, match="normalisation stats hold NaN or inf"):
        p.sample_actions(make_batch())


# ---- 9, 12. eval_libero.py: refused before any policy or simulator starts ---------------------------------
EVAL_FLAGS = [
    (["--tasks=abc"], "'abc': ids look like 3, 0,3 or 2-5"),
    (["--force-expert=1", "--force-chunks=abc"], "'abc': ids look like"),
    (["--force-expert=-5", "--force-chunks=1"], "--force-expert=-5: an expert id >= 0, or -1"),
    (["--force-chunks=1"], "--force-chunks=1 needs --force-expert=E"),
    (["--trials=0"], "--trials=0: each task has 50 fixed init states"),
    (["--n-action-steps=0"], "--n-action-steps=0 must be >= 1"),
    (["--workers=-1"], "--workers=-1 must be >= 0"),
    (["--suite=libero_100"], "--suite=libero_100 is not one of"),
]


@pytest.mark.parametrize("argv,message", EVAL_FLAGS, ids=[" ".join(a) for a, _ in EVAL_FLAGS])
def test_bad_eval_flags_are_refused_before_any_work(argv, message):
    with pytest.raises(SystemExit, match=message):
        ev.main(["--policy=smolvla-tiny", *argv])


@pytest.mark.parametrize(
    "argv,message",
    [(["--workers=a,b"], "--workers=a,b: worker counts like 1,2"), (["--steps=0"], "--steps=0 must be >= 1")],
)
def test_bad_eval_worker_bench_flags_are_refused(argv, message):
    from bench import eval_workers

    with pytest.raises(SystemExit, match=message):
        eval_workers.main(argv)


def test_bare_eval_takes_the_newest_trained_checkpoint_never_random_weights(
    tmp_path, monkeypatch, saved, capsys
):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(
        SystemExit, match="no trained checkpoint under runs/ or outputs/quickstart/: .*--policy=smolvla-tiny"
    ):
        ev.main([])
    policy = VLAPolicy.from_preset("smolvla-tiny", num_experts=0)
    save_policy(policy, tmp_path / "outputs/quickstart/moe/ckpt")
    save_policy(policy, tmp_path / "runs/newer/ckpt")
    cfg = ev.EvalConfig()
    ev.check_options(cfg)
    assert (
        cfg.policy == "runs/newer/ckpt"
        and "evaluating the newest trained checkpoint, runs/newer/ckpt" in capsys.readouterr().out
    )


# ---- 10. analysis/analyze.py -------------------------------------------------------------------------------
HEADER = {
    "type": "header",
    "versions": {},
    "protocol": {"suite": "libero_10", "num_experts": 2, "top_k": 1, "policy": "p"},
}
EPISODE = {
    "type": "episode",
    "suite": "libero_10",
    "task_id": 0,
    "trial": 0,
    "variant": "free",
    "success": True,
    "error": None,
    "steps": 10,
    "chunks": [{"chunk": 0, "t": 0, "forced": False, "expert": 1}],
}
RESULTS = [
    ("missing", None, "does not exist"),
    ("folder", "dir", "is a folder"),
    ("binary", b"\xff\xfe\x00\x81" * 50, "is not text"),
    ("no-header", [EPISODE], "has no header line"),
    (
        "header-lacks-policy",
        [{**HEADER, "protocol": {"suite": "libero_10"}}, EPISODE],
        r"protocol lacks \['policy'",
    ),
    (
        "episode-lacks-chunks",
        [HEADER, {k: v for k, v in EPISODE.items() if k != "chunks"}],
        r"episode record 0 lacks \['chunks'\]",
    ),
    (
        "chunk-lacks-expert",
        [HEADER, {**EPISODE, "chunks": [{"chunk": 0, "t": 0, "forced": False}]}],
        r"lacks \['chunks\[0\].expert'\]",
    ),
    ("header-only", [HEADER], "holds no finished episodes yet"),
]


def test_analyze_out_dir_under_a_file(tmp_path):
    (tmp_path / "r.jsonl").write_text(json.dumps(HEADER) + "\n" + json.dumps(EPISODE) + "\n")
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match="--out-dir=.*file/out: cannot create it"):
        analyze.analyze(
            analyze.AnalyzeConfig(results=str(tmp_path / "r.jsonl"), out_dir=str(tmp_path / "file" / "out"))
        )


@pytest.mark.parametrize("name,content,message", RESULTS, ids=[r[0] for r in RESULTS])
def test_bad_results_files_are_named(tmp_path, name, content, message):
    path = tmp_path / "r.jsonl"
    if content == "dir":
        path.mkdir()
    elif isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text("".join(json.dumps(x) + "\n" for x in content))
    with pytest.raises(SystemExit, match=message) as e:
        analyze.analyze(analyze.AnalyzeConfig(results=str(path), out_dir=str(tmp_path / "out")))
    assert str(path) in str(e.value)


# ---- 11. sim/demos.py --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv,message",
    [
        (["--suites="], "--suites is empty: name at least one of"),
        (["--episodes=0"], "--episodes=0 must be >= 1"),
        (["--suites=libero_11"], r"unknown suites \['libero_11'\]"),
    ],
)
def test_bad_demo_flags_are_refused(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message):
        demos.main([f"--out={tmp_path / 'd'}", *argv])
    assert not (tmp_path / "d_staging").exists()


# ---- 13. bench/speed.py: refused before anything is timed --------------------------------------------------
def libero_installed(monkeypatch, installed: bool):
    """bench/speed.py's check for LIBERO sees it present or absent, whatever this venv holds."""
    import importlib.util

    find_spec = importlib.util.find_spec
    spec = object() if installed else None
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: spec if name == "libero" else find_spec(name, *a)
    )


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--real-dtypes=bf16"], "--real-dtypes=bf16: fp32 or fp32,bf16"),
        (["--device=cuda", "--lerobot-python=python"], "lerobot is timed on the CPU only"),
        (["--device=cuda"], "torch sees no CUDA GPU here"),
        (
            ["--eval-workers=1,2", "--real=false", "--repeats=1"],
            r"needs the LIBERO simulator: pip install -e \.\[libero\]",
        ),
    ],
)
def test_bad_bench_flags_are_refused(argv, message, tmp_path, monkeypatch):
    from bench import speed as bench

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # as on the machines CI runs on
    libero_installed(monkeypatch, False)
    with pytest.raises(SystemExit, match=message):
        bench.main([*argv, f"--out={tmp_path / 'b'}"])
    assert not (tmp_path / "b").exists()  # refused before anything ran or was written


def test_bench_keeps_the_parts_it_finished_when_a_later_part_fails(tmp_path, monkeypatch):
    """The eval part failing after the others (~30 min at the real size) loses nothing already measured."""
    from bench import speed as bench

    libero_installed(monkeypatch, True)
    monkeypatch.setattr(
        bench, "run_eval", lambda cfg: (_ for _ in ()).throw(SystemExit("eval benchmark failed"))
    )
    out = tmp_path / "b"
    with pytest.raises(SystemExit, match="eval benchmark failed"):
        bench.main(["--real=false", "--repeats=1", "--eval-workers=1", f"--out={out}"])
    saved = json.loads((out / "bench.json").read_text())
    assert saved["tiny"]["tiny_step_dense_s"] > 0 and "eval" not in saved
    assert "smolvla-tiny train step" in (out / "bench.md").read_text()
    assert not list(out.glob("*.tmp"))


# ---- 1. work that can be lost or corrupted (issue 36) ------------------------------------------------------
@pytest.mark.parametrize("name", ["../../x", "../x", "/tmp/elsewhere", "a/../..", "."])
def test_a_run_name_that_leaves_the_out_dir_is_refused(tmp_path, name):
    out = tmp_path / "out" / "runs"
    out.mkdir(parents=True)
    with pytest.raises(SystemExit, match=r"--run-name=.* must be a folder name inside --out-dir"):
        run_train("--dataset=/nonexistent", f"--out-dir={out}", f"--run-name={name}")
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["out", "runs"]  # nothing written anywhere


def lerobot_copy(fixture, tmp_path, first_camera):
    """A copy of a stored lerobot fixture whose config.json lists `first_camera` first (the weights
    linked)."""
    dst = tmp_path / fixture.name
    dst.mkdir()
    for p in fixture.iterdir():
        if p.name != "ckpt":
            (dst / p.name).symlink_to(p)
    (dst / "ckpt").mkdir()
    (dst / "ckpt" / "model.safetensors").symlink_to(fixture / "ckpt" / "model.safetensors")
    cfg = json.loads((fixture / "ckpt" / "config.json").read_text())
    feats = cfg["input_features"]
    cfg["input_features"] = {
        first_camera: feats[first_camera],
        **{k: v for k, v in feats.items() if k != first_camera},
    }
    (dst / "ckpt" / "config.json").write_text(json.dumps(cfg))
    return dst


def lerobot_reference(backbone, folder):
    """-> (policy, the batch lerobot saw, lerobot's actions, the noise) for a fixture folder."""
    import test_parity_lerobot as tpl
    import test_pi0

    if backbone == "smolvla":
        policy, ref, batch = tpl.load_reference(folder, tpl.LAYOUTS[-1])
    else:
        policy = test_pi0.load_fixture_policy(folder)
        ref, meta = test_pi0.reference(folder)
        batch = {k[3:]: v for k, v in ref.items() if k.startswith("in.") and k not in ("in.noise", "in.time")}
        batch["task"] = json.loads(meta["tasks"])
    return policy, batch, ref["sample.actions"], ref["in.noise"]


@pytest.mark.parametrize("backbone", ["smolvla", "pi0"])
def test_a_lerobot_checkpoints_camera_order_is_followed(tmp_path, backbone):
    """A checkpoint listing image2 first feeds image2 first: its actions equal lerobot's reference when the
    batch's cameras are swapped, and differ from it when they are not (the order is part of the weights)."""
    from conftest import ROOT

    fixture = ROOT / "tests" / "fixtures" / f"{backbone}_lerobot"
    policy, batch, want, noise = lerobot_reference(
        backbone, lerobot_copy(fixture, tmp_path, "observation.images.image2")
    )
    assert policy.config.image_keys == ("observation.images.image2", "observation.images.image")
    swapped = {
        **batch,
        "observation.images.image": batch["observation.images.image2"],
        "observation.images.image2": batch["observation.images.image"],
    }
    got, _ = policy.sample_actions(swapped, noise=noise.clone())
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    unswapped, _ = policy.sample_actions(batch, noise=noise.clone())
    assert (unswapped - want).abs().max() > 1e-2


def test_a_dataset_with_other_camera_names_is_mapped_explicitly_or_refused(tmp_path):
    """--rename-map {dataset camera: policy camera} (lerobot's rename_map): samples carry the policy's names;
    without it the mismatch is refused with both sides listed."""
    eps = [
        {
            {
                "observation.images.image": "observation.images.top",
                "observation.images.image2": "observation.images.wrist",
            }.get(k, k): v
            for k, v in ep.items()
        }
        for ep in make_episodes(lengths=(6,))
    ]
    root = write_dataset(tmp_path / "ds", eps)
    keys = ("observation.images.image", "observation.images.image2")
    with pytest.raises(
        DatasetError,
        match=r"(?s)the policy reads cameras \['observation.images.image', "
        r"'observation.images.image2'\], dataset .* has \['observation.images.top', "
        r"'observation.images.wrist'\].*--rename-map=",
    ):
        LeRobotDataset(root, chunk_size=4, image_keys=keys)
    mapped = LeRobotDataset(
        root,
        chunk_size=4,
        image_keys=keys,
        rename_map={
            "observation.images.wrist": "observation.images.image",
            "observation.images.top": "observation.images.image2",
        },
    )
    plain = LeRobotDataset(root, chunk_size=4)
    assert torch.equal(mapped[2]["observation.images.image"], plain[2]["observation.images.wrist"])
    assert torch.equal(mapped[2]["observation.images.image2"], plain[2]["observation.images.top"])
    with pytest.raises(
        DatasetError, match=r"names \['observation.images.front'\], which dataset .* does not have"
    ):
        LeRobotDataset(root, chunk_size=4, image_keys=keys, rename_map={"observation.images.front": keys[0]})
    with pytest.raises(SystemExit, match="--rename-map=a: pairs like DATASET_KEY=POLICY_KEY"):
        run_train("--dataset=/nonexistent", f"--out-dir={tmp_path}", "--rename-map=a")


def test_init_from_fixes_the_backbone(tmp_path, dataset, capsys):
    """A pi0-tiny checkpoint with --backbone smolvla-tiny is refused; without --backbone the run is pi0-tiny,
    named and recorded so."""
    ckpt = tmp_path / "pi0ckpt"
    save_policy(VLAPolicy.from_preset("pi0-tiny", num_experts=0), ckpt)
    with pytest.raises(
        SystemExit, match=r"--backbone=smolvla-tiny, but --init-from=.* is a 'pi0-tiny' checkpoint"
    ):
        run_train(
            f"--init-from={ckpt}",
            f"--dataset={dataset}",
            f"--out-dir={tmp_path}",
            "--num-experts=2",
            "--steps=1",
            "--batch-size=2",
            "--val-every=0",
        )
    assert not (tmp_path / "smolvla-tiny-moe2").exists()
    train.main(
        [
            f"--init-from={ckpt}",
            f"--dataset={dataset}",
            f"--out-dir={tmp_path}",
            "--num-experts=2",
            "--steps=1",
            "--batch-size=2",
            "--val-every=0",
        ]
    )
    saved = json.loads((tmp_path / "pi0-tiny-moe2" / "train_config.json").read_text())
    assert saved["backbone"] == "pi0-tiny" and saved["init_from"] == str(ckpt)
    assert (
        json.loads((tmp_path / "pi0-tiny-moe2" / "ckpt" / "config.json").read_text())["config"]["backbone"]
        == "pi0-tiny"
    )


@pytest.mark.parametrize("error", ["SafetensorError", "ENOSPC"])
def test_a_full_disk_during_a_save_keeps_the_last_checkpoint_and_says_the_space_needed(
    tmp_path, monkeypatch, error
):
    import errno

    import checkpoint
    from fileio import marker
    from safetensors import SafetensorError

    policy = VLAPolicy.from_preset("smolvla-tiny", num_experts=2)
    opt = torch.optim.AdamW(policy.parameters())
    policy(make_batch(size=16))["loss"].backward()
    opt.step()
    cfg, gen, run = (
        train.TrainConfig(backbone="smolvla-tiny", init_from=""),
        torch.Generator(),
        tmp_path / "run",
    )
    checkpoint.save_checkpoint(run, policy, opt, 1, cfg, gen)
    full = (
        SafetensorError(
            'Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: "No space '
            'left on device" })'
        )
        if error == "SafetensorError"
        else OSError(errno.ENOSPC, "No space left on device")
    )
    monkeypatch.setattr(checkpoint, "save_file", lambda *a, **k: (_ for _ in ()).throw(full))
    with pytest.raises(
        SystemExit,
        match=r"could not save the step-2 checkpoint .*the last complete checkpoint, "
        r".*ckpt, is kept: the disk is full: a checkpoint needs about [\d,]+ MiB .* MiB are free "
        r".*python train.py --resume",
    ):
        checkpoint.save_checkpoint(run, policy, opt, 2, cfg, gen)
    assert marker(run / "ckpt")["step"] == 1 and sorted(p.name for p in run.iterdir()) == ["ckpt"]
    assert checkpoint.find_checkpoint(run)[1]["step"] == 1


# ---- 2. every entry point validates what it is given (issue 36) --------------------------------------------
MORE_TRAIN_FLAGS = [
    ("--seed=-1", "--seed=-1 must be >= 0"),
    ("--min-lr=0.5", r"--min-lr=0.5 must be <= --lr \(0.0003\)"),
    ("--delta-action-dims=-1", "--delta-action-dims=-1 must be >= 0"),
    ("--lora-targets=gate,fc1", r"--lora-targets=\('gate', 'fc1'\) must be a comma list of gate, up, down"),
    ("--router-input=vlm", "--router-input='vlm' must be context"),
]


@pytest.mark.parametrize("flag,message", MORE_TRAIN_FLAGS, ids=[f for f, _ in MORE_TRAIN_FLAGS])
def test_more_bad_training_flags_are_refused_before_any_work(tmp_path, flag, message):
    with pytest.raises(SystemExit, match=message):
        run_train("--dataset=/nonexistent", "--num-experts=4", f"--out-dir={tmp_path}", flag)
    assert not any(tmp_path.iterdir())


def test_options_that_do_not_fit_the_dataset_are_messages_not_tracebacks(tmp_path, dataset):
    with pytest.raises(
        SystemExit,
        match=r"cannot build the policy: delta_action_dims=9 \(--delta-action-dims\) "
        r"exceeds the state/action widths \(8, 7\)",
    ):
        run_train(f"--dataset={dataset}", f"--out-dir={tmp_path}", "--delta-action-dims=9", "--steps=1")
    with pytest.raises(SystemExit, match=r"--batch-size=100000000: one batch of samples alone needs .* GiB"):
        run_train(
            f"--dataset={dataset}",
            f"--out-dir={tmp_path}",
            "--batch-size=100000000",
            "--steps=1",
            "--run-name=big",
        )
    assert not (tmp_path / "big" / "log.jsonl").exists()


def test_resume_accepts_the_ckpt_folder_and_refuses_a_stop_before_its_step(tmp_path, dataset, capsys):
    common = [
        f"--dataset={dataset}",
        f"--out-dir={tmp_path}",
        "--run-name=r",
        "--batch-size=2",
        "--val-every=0",
    ]
    run_train(*common, "--steps=3", "--stop-at=2")
    with pytest.raises(
        SystemExit, match="already holds a run's checkpoint: continue it with python train.py --resume"
    ):
        run_train(*common, "--steps=3")  # a new run in its folder would overwrite it
    with pytest.raises(SystemExit, match=r"--stop-at=2, but .*r is already at step 2"):
        train.main(["--resume", str(tmp_path / "r" / "ckpt"), "--stop-at=2"])
    assert f"is a run's checkpoint: resuming its run, {tmp_path / 'r'}" in capsys.readouterr().out
    train.main(["--resume", str(tmp_path / "r" / "ckpt")])
    assert (
        "resumed" in capsys.readouterr().out
        and json.loads((tmp_path / "r/ckpt/COMPLETE").read_text())["step"] == 3
    )


def test_a_dataset_without_fps_is_named(tmp_path, dataset):
    root, path = corrupt_copy(dataset, tmp_path / "ds", "meta/info.json", "keep")
    info = json.loads(path.read_text())
    del info["fps"]
    path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"info.json has no valid fps \(got None\)"):
        LeRobotDataset(root)


def train_help_imports():
    import subprocess
    import sys
    from conftest import ROOT

    code = (
        "import runpy, sys\nsys.argv = ['train.py', '-h']\ntry:\n"
        "    runpy.run_path('train.py', run_name='__main__')\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))"
    )
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    return p.stdout


def test_train_help_comes_before_torch_and_transformers_load():
    out = train_help_imports()
    assert "--lb-coef" in out and out.strip().endswith("[]"), out[-500:]


MORE_EVAL_FLAGS = [
    (["--worker-timeout=nan"], "--worker-timeout=nan must be a finite number of seconds > 0"),
    (["--batch-wait=-1"], "--batch-wait=-1.0 must be a finite number of seconds >= 0"),
    (["--tasks=5-2"], "'5-2': the range 5-2 is empty; a range runs low-high, e.g. 2-5"),
    (["--tasks=,"], "--tasks=',' names no task"),
    (["--seed=-1"], "--seed=-1 must be >= 0"),
]


@pytest.mark.parametrize("argv,message", MORE_EVAL_FLAGS, ids=[" ".join(a) for a, _ in MORE_EVAL_FLAGS])
def test_more_bad_eval_flags_are_refused_before_any_work(argv, message):
    with pytest.raises(SystemExit, match=message):
        ev.main(["--policy=smolvla-tiny", *argv])


def unknown_backbone(folder):
    cfg = json.loads((folder / "config.json").read_text())
    cfg["config"]["backbone"] = "gr00t-tiny"
    (folder / "config.json").write_text(json.dumps(cfg))
    return folder


EVAL_POLICIES = [
    ("missing", lambda root: root / "nope", "checkpoint folder .*nope' does not exist"),
    ("a-file", lambda root: root / "moe" / "config.json", "config.json' is a file; a checkpoint is a folder"),
    (
        "a-run-folder",
        lambda root: root,
        "is a training run folder, not a checkpoint: pass its checkpoint, .*ckpt",
    ),
    (
        "offline-hub-id",
        lambda root: "someone/policy",
        "could not get checkpoint 'someone/policy' from the Hugging Face hub",
    ),
    ("unknown-backbone", lambda root: unknown_backbone(root / "moe"), "unknown backbone 'gr00t-tiny'"),
]


@pytest.mark.parametrize("name,where,message", EVAL_POLICIES, ids=[c[0] for c in EVAL_POLICIES])
def test_a_bad_eval_policy_is_a_message_naming_the_flag(tmp_path, saved, name, where, message):
    import shutil

    shutil.copytree(saved / "moe", tmp_path / "moe")
    shutil.copytree(saved / "moe", tmp_path / "ckpt")  # tmp_path as a run folder: RUN/ckpt
    cfg = ev.EvalConfig(policy=str(where(tmp_path)))
    with pytest.raises(SystemExit, match=f"--policy=.*: .*{message}"):
        ev.load_policy(cfg, "cpu")


def test_bare_eval_defaults_to_the_tasks_the_checkpoint_was_trained_on(tmp_path, monkeypatch, capsys):
    """train.py records the LIBERO tasks of a sim/demos.py dataset in the checkpoint (trained_on.json); a bare
    eval_libero.py evaluates those, and says so; --suite gives the full protocol."""
    sources = ["libero_object_task01_seed0000003", "libero_object_task03_seed0000007"]
    root = write_dataset(
        tmp_path / "ds", make_episodes(lengths=(8, 6)), extra_info={"episode_sources": sources}
    )
    run_train(
        f"--dataset={root}",
        f"--out-dir={tmp_path / 'runs'}",
        "--run-name=r",
        "--steps=1",
        "--batch-size=2",
        "--val-every=0",
        "--num-experts=2",
    )
    trained = json.loads((tmp_path / "runs/r/ckpt/trained_on.json").read_text())
    assert trained == {"dataset": str(root), "tasks": {"libero_object": [1, 3]}}
    monkeypatch.chdir(tmp_path)
    seen = []
    monkeypatch.setattr(ev, "evaluate", lambda cfg: seen.append((cfg.suite, cfg.tasks)))
    ev.main([])
    ev.main(["--suite=libero_10"])
    assert seen == [("libero_object", "1,3"), ("libero_10", "all")]
    assert "runs/r/ckpt was trained on libero_object tasks 1,3: evaluating those" in capsys.readouterr().out


def test_bad_bench_counts_are_refused(tmp_path):
    from bench import speed as bench

    for argv, message in (
        (["--repeats=0"], "--repeats=0: each must be >= 1"),
        (["--eval-workers=a"], "--eval-workers=a: worker counts like 1,2"),
    ):
        with pytest.raises(SystemExit, match=message):
            bench.main([*argv, "--real=false", f"--out={tmp_path / 'b'}"])
    assert not (tmp_path / "b").exists()


# the library API: each bad argument is named, with what was expected
def padded_everywhere(b):
    return torch.ones_like(b["action_is_pad"])


API_CALLS = [
    (
        "nan-noise",
        lambda p: p.sample_actions(make_batch(), noise=torch.full((2, 50, 32), float("nan"))),
        "noise holds NaN or inf",
    ),
    (
        "int-noise",
        lambda p: p.sample_actions(make_batch(), noise=torch.zeros(2, 50, 32, dtype=torch.long)),
        "noise must be a float torch tensor",
    ),
    (
        "0x0-image",
        lambda p: p.sample_actions(with_("observation.images.image", torch.zeros(2, 3, 0, 0))),
        r"has shape \(2, 3, 0, 0\), expected \(B=2, 3, H, W\) with H, W >= 1",
    ),
    (
        "empty-batch",
        lambda p: p.sample_actions({**make_batch(), "observation.state": torch.zeros(0, 8)}),
        "observation.state is empty",
    ),
    (
        "non-utf8-task",
        lambda p: p.sample_actions(with_("task", ["open the dr\udcffawer", "x"])),
        "task 0 .* is not valid UTF-8",
    ),
    (
        "fully-padded",
        lambda p: p(with_("action_is_pad", padded_everywhere)),
        "marks every action of the batch as padding",
    ),
    ("nan-time", lambda p: p(make_batch(), time=torch.tensor([0.5, float("nan")])), "time holds NaN or inf"),
    ("time-2", lambda p: p(make_batch(), time=torch.tensor([0.5, 2.0])), r"time has values outside \[0, 1\]"),
    ("time-shape", lambda p: p(make_batch(), time=torch.rand(3)), r"time has shape \(3,\), expected \(2,\)"),
    (
        "train-nan-noise",
        lambda p: p(make_batch(), noise=torch.full((2, 50, 32), float("inf"))),
        "noise holds NaN or inf",
    ),
    (
        "force-expert-9",
        lambda p: p.sample_actions(make_batch(), force_expert=9),
        r"force_expert must be -1 or in \[0, 1\]",
    ),
]


@pytest.mark.parametrize("name,call,message", API_CALLS, ids=[c[0] for c in API_CALLS])
def test_bad_library_calls_name_the_argument(policy, name, call, message):
    with pytest.raises((ValueError, TypeError), match=message):
        call(policy)


def stats(std=1.0, mean=0.0, **extra):
    return {
        "observation.state": {"mean": [mean] * 8, "std": [std] * 8},
        "action": {"mean": [0.0] * 7, "std": [1.0] * 7},
        **extra,
    }


STATS = [
    (
        "negative-std",
        stats(std=-0.5),
        r"observation.state std has negative entries .* a standard deviation is >= 0",
    ),
    ("nan-mean", stats(mean=float("nan")), "observation.state stats hold NaN or inf"),
    (
        "negative-action-std",
        {**stats(), "action": {"mean": [0.0] * 7, "std": [-1.0] * 7}},
        "action std has negative",
    ),
    (
        "no-std",
        {"observation.state": {"mean": [0.0] * 8}, "action": stats()["action"]},
        r"stats\['observation.state'\] must hold numeric 'mean' and 'std'",
    ),
    ("text", stats(std="big"), r"must hold numeric 'mean' and 'std'"),
]


@pytest.mark.parametrize("name,bad,message", STATS, ids=[c[0] for c in STATS])
def test_bad_normalisation_stats_are_refused_and_the_old_ones_kept(name, bad, message):
    p = VLAPolicy.from_preset("smolvla-tiny", num_experts=0)
    p.set_normalization(stats(std=2.0))
    with pytest.raises(ValueError, match=message):
        p.set_normalization(bad)
    assert torch.equal(p.state_std, torch.full((8,), 2.0))  # a refused call changes nothing


# ---- 3. first run: quiet workers ---------------------------------------------------------------------------
def test_a_worker_ends_quietly_when_its_parent_goes_away(monkeypatch):
    """Stopping an evaluation (Ctrl-C) closes the parent's pipe ends: a worker then returns, its env closed,
    without a BrokenPipeError or EOFError traceback, and it ignores the Ctrl-C itself."""
    import multiprocessing as mp
    import signal

    from sim import libero_env, workers

    closed = []

    class Runner:
        def __init__(self, **kw):
            pass

        def start(self, *args):
            return {"frame": None, "done": False, "steps": 0}

        def close(self):
            closed.append(True)

    monkeypatch.setattr(libero_env, "EpisodeRunner", Runner)
    previous = signal.getsignal(signal.SIGINT)
    try:
        for parent_sends in (False, True):
            parent, child = mp.Pipe()
            if parent_sends:  # a request the worker answers after the parent has gone: BrokenPipeError
                parent.send(("start", (0, 0, None)))
            parent.close()
            workers.worker_loop(child, {})
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
    assert closed == [True, True]


def test_suite_lookups_print_no_robosuite_or_task_order_lines():
    """Every worker process looks its suite up: robosuite's macro-file warning and LIBERO's task-order line
    would print again per worker start."""
    import subprocess
    import sys
    from conftest import ROOT

    pytest.importorskip("libero.libero")
    p = subprocess.run(
        [sys.executable, "-c", "from sim import libero_env as le; le.get_suite('libero_object')"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert "macro file" not in p.stdout + p.stderr and "Applying task order" not in p.stdout + p.stderr
