"""Every bad input a user can give gets a clear error (the file or flag, what is wrong, what to do), and
invalid numbers are refused before any work starts. One parametrised case per input; the README's
troubleshooting section lists them with their messages. All in-process and fast: no training step runs.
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
    ("--num-workers=2", "--num-workers=2 must be >= 0, and 0 with --cache-frames"),  # tiny presets cache frames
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
    with pytest.raises(SystemExit, match="(?s)HuggingFaceVLA/libero.*Offline\\?.*quickstart.sh.*smolvla-tiny"):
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


DATASET_FILES = [("data/chunk-000/file-000.parquet", "truncate", "is not a readable parquet file"),
                 ("data/chunk-000/file-000.parquet", "garbage", "is not a readable parquet file"),
                 ("meta/tasks.parquet", "truncate", "is not a readable parquet file"),
                 ("meta/info.json", "truncate", "info.json is not valid JSON"),
                 ("meta/stats.json", "garbage", "stats.json is not valid JSON")]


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
    ("truncated", lambda f: corrupt_copy(f, f.with_name("x"), "model.safetensors", "truncate")[0], "model.safetensors is not a readable safetensors file"),
    ("garbage", lambda f: corrupt_copy(f, f.with_name("x"), "model.safetensors", "garbage")[0], "model.safetensors is not a readable safetensors file"),
    ("empty", lambda f: corrupt_copy(f, f.with_name("x"), "model.safetensors", "empty")[0], "model.safetensors is not a readable safetensors file"),
    ("config.json", lambda f: corrupt_copy(f, f.with_name("x"), "config.json", "truncate")[0], "config.json is not valid JSON"),
    ("no-router", lambda f: edit_weights(f, lambda sd: {k: v for k, v in sd.items() if not k.startswith("router.")}) or f,
     "this MoE checkpoint lacks 4 of its LoRA/router tensors"),
    ("no-lora", lambda f: edit_weights(f, lambda sd: {k: v for k, v in sd.items() if ".lora_A_gate" not in k}) or f,
     "lacks 2 of its LoRA/router tensors"),
    ("nan-weight", lambda f: edit_weights(f, lambda sd: {**sd, "backbone.state_proj.weight": sd["backbone.state_proj.weight"] * float("nan")}) or f,
     r"1 tensors hold NaN or inf, e.g. \['backbone.state_proj.weight'\]"),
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
    ("nan-state", with_("observation.state", lambda b: b["observation.state"].index_fill(1, torch.tensor([0]), float("nan"))),
     {}, "observation.state holds NaN or inf"),
    ("inf-state", with_("observation.state", lambda b: b["observation.state"] * float("inf")), {}, "observation.state holds NaN or inf"),
    ("nan-image", with_("observation.images.image", lambda b: b["observation.images.image"] * float("nan")), {},
     r"observation.images.image has values outside \[0, 1\]"),
    ("0-255-floats", with_("observation.images.image", lambda b: b["observation.images.image"] * 255), {},
     r"outside \[0, 1\] .*or uint8 0..255"),
    ("int64-image", with_("observation.images.image", lambda b: (b["observation.images.image"] * 255).long()), {}, "has dtype torch.int64"),
    ("task-None", with_("task", None), {}, "task must be a list of B=2 instruction strings"),
    ("3-tasks", with_("task", ["a", "b", "c"]), {}, "3 task strings for 2 states"),
    ("batch-mismatch", with_("observation.images.image2", lambda b: b["observation.images.image2"][:1]), {}, r"expected \(B=2, 3, H, W\)"),
    ("num_steps=-1", make_batch(), {"num_steps": -1}, "num_steps=-1: the Euler sampler needs an integer >= 1"),
    ("list-state", with_("observation.state", object()), {}, "observation.state must be a torch tensor or numpy array"),
]


@pytest.mark.parametrize("name,batch,kw,message", POLICY_CALLS, ids=[c[0] for c in POLICY_CALLS])
def test_bad_policy_calls_say_what_is_wrong(policy, name, batch, kw, message):
    with pytest.raises((ValueError, TypeError), match=message):
        policy.sample_actions(batch, **kw)


TRAIN_BATCHES = [("is_pad-shape", with_("action_is_pad", lambda b: b["action_is_pad"][:, :10]), r"action_is_pad has shape \(2, 10\), expected \(B, 50\) with B = 2"),
                 ("action-batch", with_("action", lambda b: b["action"][:1]), r"action has shape \(1, 50, 7\), expected \(B, 50, 7\) with B = 2"),
                 ("nan-action", with_("action", lambda b: b["action"] * float("nan")), "action holds NaN or inf")]


@pytest.mark.parametrize("name,batch,message", TRAIN_BATCHES, ids=[c[0] for c in TRAIN_BATCHES])
def test_bad_training_batches_say_what_is_wrong(policy, name, batch, message):
    with pytest.raises(ValueError, match=message):
        policy(batch)


def test_numpy_and_uint8_inputs_are_converted_as_documented(policy):
    batch = make_batch()
    noise = torch.randn(2, 50, 32, generator=torch.Generator().manual_seed(0))
    img8 = {k: (batch[k] * 255).round().to(torch.uint8) for k in ("observation.images.image", "observation.images.image2")}
    want, _ = policy.sample_actions({**batch, **{k: v.float() / 255 for k, v in img8.items()}}, noise=noise)
    got, _ = policy.sample_actions({**batch, **img8, "observation.state": batch["observation.state"].numpy()}, noise=noise)
    torch.testing.assert_close(got, want, atol=0, rtol=0)


def test_nan_normalisation_stats_are_not_called_missing(policy):
    p = VLAPolicy.from_preset("smolvla-tiny", num_experts=0)
    p.state_std[3] = float("nan")
    with pytest.raises(RuntimeError, match="normalisation stats hold NaN or inf"):
        p.sample_actions(make_batch())


# ---- 9, 12. eval_libero.py: refused before any policy or simulator starts ---------------------------------
EVAL_FLAGS = [(["--tasks=abc"], "'abc': ids look like 3, 0,3 or 2-5"),
              (["--force-expert=1", "--force-chunks=abc"], "'abc': ids look like"),
              (["--force-expert=-5", "--force-chunks=1"], "--force-expert=-5: an expert id >= 0, or -1"),
              (["--force-chunks=1"], "--force-chunks=1 needs --force-expert=E"),
              (["--trials=0"], "--trials=0: each task has 50 fixed init states"),
              (["--n-action-steps=0"], "--n-action-steps=0 must be >= 1"),
              (["--workers=-1"], "--workers=-1 must be >= 0"),
              (["--suite=libero_100"], "--suite=libero_100 is not one of")]


@pytest.mark.parametrize("argv,message", EVAL_FLAGS, ids=[" ".join(a) for a, _ in EVAL_FLAGS])
def test_bad_eval_flags_are_refused_before_any_work(argv, message):
    with pytest.raises(SystemExit, match=message):
        ev.main(["--policy=smolvla-tiny", *argv])


@pytest.mark.parametrize("argv,message", [(["--workers=a,b"], "--workers=a,b: worker counts like 1,2"),
                                          (["--steps=0"], "--steps=0 must be >= 1")])
def test_bad_eval_worker_bench_flags_are_refused(argv, message):
    from bench import eval_workers

    with pytest.raises(SystemExit, match=message):
        eval_workers.main(argv)


def test_bare_eval_takes_the_newest_trained_checkpoint_never_random_weights(tmp_path, monkeypatch, saved, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match="no trained checkpoint under runs/ or outputs/quickstart/: .*--policy=smolvla-tiny"):
        ev.main([])
    policy = VLAPolicy.from_preset("smolvla-tiny", num_experts=0)
    save_policy(policy, tmp_path / "outputs/quickstart/moe/ckpt")
    save_policy(policy, tmp_path / "runs/newer/ckpt")
    cfg = ev.EvalConfig()
    ev.check_options(cfg)
    assert cfg.policy == "runs/newer/ckpt" and "evaluating the newest trained checkpoint, runs/newer/ckpt" in capsys.readouterr().out


# ---- 10. analysis/analyze.py --------------------------------------------------------------------------------------
HEADER = {"type": "header", "versions": {}, "protocol": {"suite": "libero_10", "num_experts": 2, "top_k": 1, "policy": "p"}}
EPISODE = {"type": "episode", "suite": "libero_10", "task_id": 0, "trial": 0, "variant": "free", "success": True,
           "error": None, "steps": 10, "chunks": [{"chunk": 0, "t": 0, "forced": False, "expert": 1}]}
RESULTS = [("missing", None, "does not exist"), ("folder", "dir", "is a folder"),
           ("binary", b"\xff\xfe\x00\x81" * 50, "is not text"),
           ("no-header", [EPISODE], "has no header line"),
           ("header-lacks-policy", [{**HEADER, "protocol": {"suite": "libero_10"}}, EPISODE], r"protocol lacks \['policy'"),
           ("episode-lacks-chunks", [HEADER, {k: v for k, v in EPISODE.items() if k != "chunks"}], r"episode record 0 lacks \['chunks'\]"),
           ("chunk-lacks-expert", [HEADER, {**EPISODE, "chunks": [{"chunk": 0, "t": 0, "forced": False}]}], r"lacks \['chunks\[0\].expert'\]"),
           ("header-only", [HEADER], "holds no finished episodes yet")]


def test_analyze_out_dir_under_a_file(tmp_path):
    (tmp_path / "r.jsonl").write_text(json.dumps(HEADER) + "\n" + json.dumps(EPISODE) + "\n")
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match="--out-dir=.*file/out: cannot create it"):
        analyze.analyze(analyze.AnalyzeConfig(results=str(tmp_path / "r.jsonl"), out_dir=str(tmp_path / "file" / "out")))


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


# ---- 11. sim/demos.py ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv,message", [(["--suites="], "--suites is empty: name at least one of"),
                                          (["--episodes=0"], "--episodes=0 must be >= 1"),
                                          (["--suites=libero_11"], r"unknown suites \['libero_11'\]")])
def test_bad_demo_flags_are_refused(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message):
        demos.main([f"--out={tmp_path / 'd'}", *argv])
    assert not (tmp_path / "d_staging").exists()


# ---- 13. bench/speed.py: refused before anything is timed -------------------------------------------------------
def libero_installed(monkeypatch, installed: bool):
    """bench/speed.py's check for LIBERO sees it present or absent, whatever this venv holds."""
    import importlib.util

    find_spec = importlib.util.find_spec
    spec = object() if installed else None
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: spec if name == "libero" else find_spec(name, *a))


@pytest.mark.parametrize("argv,message", [(["--real-dtypes=bf16"], "--real-dtypes=bf16: fp32 or fp32,bf16"),
                                          (["--device=cuda", "--lerobot-python=python"], "lerobot is timed on the CPU only"),
                                          (["--device=cuda"], "torch sees no CUDA GPU here"),
                                          (["--eval-workers=1,2", "--real=false", "--repeats=1"], r"needs the LIBERO simulator: pip install -e \.\[libero\]")])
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
    monkeypatch.setattr(bench, "run_eval", lambda cfg: (_ for _ in ()).throw(SystemExit("eval benchmark failed")))
    out = tmp_path / "b"
    with pytest.raises(SystemExit, match="eval benchmark failed"):
        bench.main(["--real=false", "--repeats=1", "--eval-workers=1", f"--out={out}"])
    saved = json.loads((out / "bench.json").read_text())
    assert saved["tiny"]["tiny_step_dense_s"] > 0 and "eval" not in saved
    assert "smolvla-tiny train step" in (out / "bench.md").read_text()
    assert not list(out.glob("*.tmp"))
