"""Fine-tune a VLA on a LeRobot dataset: the paper's MoE and its dense baseline through one plain loop.

CPU toy run (random-init tiny model, a local dataset, e.g. one sim/demos.py wrote):
    python train.py --backbone smolvla-tiny --dataset=outputs/demos --steps=300 --batch-size=8
The paper's runs (one GPU, hub reachable; same start, same optimisation, only the FFN differs):
    python train.py --backbone smolvla --dataset=HuggingFaceVLA/libero --num-experts 16 --top-k 1 \\
        --run-name=moe
    python train.py --backbone smolvla --dataset=HuggingFaceVLA/libero --num-experts 0 --run-name=dense
    python train.py --backbone pi0 --dataset=HuggingFaceVLA/libero --num-experts 16   # one GPU, VLM frozen
    python train.py --backbone pi0-tiny --dataset=outputs/demos --steps=300             # CPU smoke run
Several GPUs (PyTorch DDP; --batch-size is per GPU):
    torchrun --nproc_per_node=4 train.py --backbone smolvla --dataset=HuggingFaceVLA/libero
Resume an interrupted run exactly where its last checkpoint stopped:
    python train.py --resume runs/moe

What is trained (--train): "expert" (default) = the action expert, its five projections (incl. the
state projection W_s), LoRA experts and router, the VLM frozen: the paper's baseline finetunes the
action expert and the MoE adds experts + router on top. "lora" = LoRA experts + router only.
"all" = everything, the VLM too.
"""

import json
import math
import os
import signal
import sys
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path

import cli  # the standard library only: -h is answered before torch and transformers load


@dataclass
class TrainConfig:
    # the paper's MoE (backbone.VLAConfig holds the same fields; a checkpoint keeps its own)
    num_experts: int = 16  # E, LoRA experts in every action-expert FFN; 0 = the dense baseline
    top_k: int = 1  # k experts mixed per forward pass
    lora_rank: int = 16  # r
    lora_alpha: float = 16.0  # alpha; LoRA scale alpha / r
    lora_targets: tuple = ("gate", "up", "down")  # which FFN projections carry expert deltas
    router_hidden: int = 256  # router MLP width
    router_sees_action: bool = False  # router also sees the pooled noised chunk and time (Fig. 1 caption)
    router_input: str = (
        "context"  # context: eq. (2)'s [pool(VLM) || W_s s] | state: the normalised state alone
    )
    lb_coef: float = 0.01  # lambda_LB, Switch balancing loss weight (paper: 0.01)
    z_coef: float = 0.0  # ST-MoE router z-loss weight (off in the paper)
    delta_action_dims: int = 0  # N action dims learnt relative to the state (openpi LIBERO: 6); 0 = off
    # the run
    backbone: str = "smolvla"  # preset: smolvla (starts from init_from) or smolvla-tiny (random init, CPU)
    init_from: str = "lerobot/smolvla_base"  # pretrained checkpoint (folder or hub id); "" = random init
    dataset: str = "HuggingFaceVLA/libero"  # LeRobot dataset folder or hub id (v3.0 or v2.1)
    rename_map: str = (
        ""  # dataset cameras onto the policy's: DATASET_KEY=POLICY_KEY,... (lerobot's rename_map)
    )
    out_dir: str = "runs"  # runs are written to out_dir/run_name
    run_name: str = ""  # default: <backbone>-moe<E> or <backbone>-dense
    resume: str = ""  # a run folder to continue from its last checkpoint (its saved config is used)
    stop_at: int = 0  # stop, checkpointed, after this step (split a run across jobs); 0 = run to `steps`
    max_minutes: float = 0.0  # stop, checkpointed, after this much wall time (CPU budgets); 0 = no limit
    train: str = "expert"  # what is trained: expert | lora | all (see the docstring)
    steps: int = 20000  # optimiser steps (paper: 20K)
    batch_size: int = 32  # samples per GPU per micro-step
    grad_accum: int = 1  # micro-steps per optimiser step
    lr: float = 1e-4  # peak learning rate (lerobot SmolVLA recipe)
    min_lr: float = 2.5e-6  # cosine floor
    warmup_steps: int = 1000  # linear warmup
    weight_decay: float = 1e-10  # AdamW weight decay (lerobot SmolVLA recipe)
    grad_clip: float = 10.0  # clip the global grad norm to this
    val_fraction: float = 0.05  # episodes held out for validation
    val_every: int = 500  # validation flow-matching loss every N steps (0 = never)
    val_batches: int = 8  # batches per validation
    log_every: int = 10  # one log line (and JSONL record) every N steps
    save_every: int = 1000  # checkpoint every N steps (and at the end)
    keep_every: int = (
        0  # also keep the policy of every N-th step in run/snapshots/step_N (learning curves); 0 = no
    )
    num_workers: int = 4  # DataLoader worker processes
    cache_frames: bool = (
        False  # decode each frame once, kept at the policy's input size (batches.ResizedFrames)
    )
    random_shift: float = (
        0.0  # augmentation: translate each training image by up to this fraction of its width (DrQ)
    )
    balance_suites: bool = False  # each suite of a sim/demos.py mix about equally often (oversampled)
    fixed_batch: bool = False  # overfit one batch with fixed noise and time: a learning check, not training
    seed: int = 0  # one seed for init, data order, noise and time
    device: str = "auto"  # auto = cuda > mps > cpu
    dtype: str = "auto"  # auto (bf16 autocast on CUDA, fp32 elsewhere) | fp32 | bf16 (autocast, any device)
    threads: int = 0  # CPU torch threads; 0 = torch's default (all cores)
    wandb: bool = (
        False  # also log to Weights & Biases (pip install wandb; WANDB_MODE=offline needs no network)
    )
    tensorboard: bool = (
        False  # also log to TensorBoard event files in run/tensorboard (pip install tensorboard)
    )


if __name__ == "__main__" and any(a in ("-h", "--help") for a in sys.argv[1:]):  # ~0.1 s instead of ~10 s
    print(cli.usage(TrainConfig, __doc__))
    sys.exit(0)

# the heavy imports, after the -h answer above
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

import fileio  # noqa: E402
import fast  # noqa: E402
import flow_matching as fm  # noqa: E402
from backbone import MOE_OPTIONS, PRESETS, is_tiny  # noqa: E402
from checkpoint import backbone_of, find_checkpoint, load_weights, save_checkpoint  # noqa: E402
from data.batches import BatchStream, ResizedFrames, suite_balanced_pool  # noqa: E402
from data.lerobot_dataset import (  # noqa: E402
    CORRUPT,
    DatasetError,
    LeRobotDataset,
    libero_tasks,
    resolve_dataset,
)
from fileio import read_json  # noqa: E402
from policy import VLAPolicy, random_shift, resize_with_pad  # noqa: E402
from router import routing_stats  # noqa: E402
from tracking import Tracker  # noqa: E402

# The VLAConfig fields train.py sets (--num-experts 16, --lora-targets=gate,up, ...): TrainConfig's first
# block, with VLAConfig's defaults except the paper's E = 16 (tests/test_train.py checks they stay in step).
MODEL_OPTIONS = MOE_OPTIONS + ("delta_action_dims",)


RESUME_OVERRIDES = (
    "stop_at",
    "max_minutes",
    "num_workers",
    "cache_frames",
    "device",
    "log_every",
    "val_every",
    "save_every",
    "wandb",
    "tensorboard",
)
# training defaults for the CPU-sized presets (backbone.is_tiny: random init, no hub); others keep the above
TINY_DEFAULTS = {
    "init_from": "",
    "batch_size": 8,
    "warmup_steps": 20,
    "lr": 3e-4,
    "num_workers": 0,
    "cache_frames": True,
    "threads": 1,
    "log_every": 5,
    "val_every": 50,
    "save_every": 100,
}

PUBLISHED_DEFAULTS = {"pi0": {"init_from": "lerobot/pi0", "lr": 2.5e-5}}  # openpi's pi0 recipe: lr 2.5e-5


def get_lr(step: int, cfg: TrainConfig) -> float:
    """Linear warmup, then cosine to min_lr. A pure function of step: the step is the scheduler state."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * progress))


def build(cfg: TrainConfig, feats: dict) -> VLAPolicy:
    dims = dict(state_dim=feats["observation.state"]["shape"][0], action_dim=feats["action"]["shape"][0])
    moe = {**{k: getattr(cfg, k) for k in MODEL_OPTIONS}, **dims}
    if cfg.init_from:
        policy = VLAPolicy.from_pretrained(cfg.init_from, **moe)
    else:
        frozen = (
            ""
            if cfg.train == "all"
            else f"; --train={cfg.train} keeps its random VLM frozen (--train=all trains it)"
        )
        print(f"init_from is empty: {cfg.backbone} starts from RANDOM weights (seed {cfg.seed}){frozen}")
        policy = VLAPolicy.from_preset(cfg.backbone, seed=cfg.seed, **moe)
    for name, p in policy.named_parameters():
        new = ".lora_" in name or name.startswith("router.")
        p.requires_grad_(
            cfg.train == "all" or new or (cfg.train == "expert" and not name.startswith("backbone.vlm."))
        )
    return policy


def stays_inside(run_name: str) -> bool:
    """--run-name names a folder under --out-dir (subfolders allowed), never one outside it or out_dir
    itself."""
    parts = Path(run_name).parts
    return not run_name or (not Path(run_name).is_absolute() and ".." not in parts and bool(parts))


def check_config(cfg: TrainConfig):
    """Refuse impossible values before any work starts; each message names the flag and the valid range."""
    rules = [
        ("num_experts", cfg.num_experts >= 0, ">= 0 (0 = dense)"),
        ("steps", cfg.steps >= 0, ">= 0"),
        (
            "top_k",
            cfg.num_experts == 0 or 1 <= cfg.top_k <= cfg.num_experts,
            f"in 1..num_experts ({cfg.num_experts})",
        ),
        ("lora_rank", cfg.lora_rank >= 1, ">= 1"),
        ("batch_size", cfg.batch_size >= 1, ">= 1"),
        ("grad_accum", cfg.grad_accum >= 1, ">= 1"),
        ("lr", cfg.lr > 0, "> 0"),
        ("min_lr", cfg.min_lr >= 0, ">= 0"),
        ("warmup_steps", cfg.warmup_steps >= 0, ">= 0"),
        ("grad_clip", cfg.grad_clip > 0, "> 0"),
        ("val_fraction", 0 <= cfg.val_fraction < 1, "in [0, 1): the share of episodes held out"),
        ("val_every", cfg.val_every >= 0, ">= 0 (0 = never)"),
        ("val_batches", cfg.val_batches >= 1, ">= 1"),
        ("log_every", cfg.log_every >= 1, ">= 1"),
        ("save_every", cfg.save_every >= 1, ">= 1"),
        (
            "keep_every",
            cfg.keep_every >= 0 and cfg.keep_every % max(1, cfg.save_every) == 0,
            "a multiple of --save-every, or 0",
        ),
        (
            "num_workers",
            cfg.num_workers >= 0 and not (cfg.cache_frames and cfg.num_workers),
            ">= 0, and 0 with --cache-frames (each worker would hold its own copy)",
        ),
        ("stop_at", cfg.stop_at >= 0, ">= 0"),
        ("max_minutes", cfg.max_minutes >= 0, ">= 0"),
        ("threads", cfg.threads >= 0, ">= 0"),
        ("random_shift", 0 <= cfg.random_shift < 0.5, "in [0, 0.5): a fraction of the image width"),
        ("train", cfg.train in ("expert", "lora", "all"), "expert, lora or all"),
        (
            "device",
            cfg.device in ("auto", "cpu", "cuda", "mps") or cfg.device.startswith("cuda:"),
            "auto, cpu, cuda, cuda:N or mps",
        ),
        ("seed", cfg.seed >= 0, ">= 0"),
        ("delta_action_dims", cfg.delta_action_dims >= 0, ">= 0 (0 = off; openpi LIBERO: 6)"),
        (
            "lora_targets",
            bool(cfg.lora_targets) and set(cfg.lora_targets) <= {"gate", "up", "down"},
            "a comma list of gate, up, down (the FFN projections)",
        ),
        ("router_input", cfg.router_input in ("context", "state"), "context (eq. 2) or state"),
        ("lora_alpha", cfg.lora_alpha > 0, "> 0"),
        ("router_hidden", cfg.router_hidden >= 1, ">= 1"),
        ("lb_coef", cfg.lb_coef >= 0, ">= 0"),
        ("z_coef", cfg.z_coef >= 0, ">= 0"),
        ("min_lr", cfg.min_lr <= cfg.lr, f"<= --lr ({cfg.lr}): the cosine decays from --lr down to it"),
        (
            "run_name",
            stays_inside(cfg.run_name),
            f"a folder name inside --out-dir ({cfg.out_dir!r}): no absolute path, no '..'",
        ),
    ]
    bad = [f"--{k.replace('_', '-')}={getattr(cfg, k)!r} must be {why}" for k, ok, why in rules if not ok]
    if bad:
        raise SystemExit("; ".join(bad))
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device={cfg.device}, but torch sees no CUDA GPU here; use --device=auto or cpu")


def catch_stop_signals() -> tuple[list, dict]:
    """SIGINT and SIGTERM set a flag (the list gets the signal) that the loop checks after each step; it
    then saves and exits 128 + the signal. A second one stops at once, as the default handlers do.
    -> (the list, the previous handlers to restore)."""
    got, previous = [], {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(sig, frame):
        if got:
            signal.signal(sig, signal.SIG_DFL)
            os.kill(os.getpid(), sig)
            return
        got.append(sig)
        print(
            f"\n{signal.Signals(sig).name}: stopping after this step, checkpointed (send it again to stop "
            f"now, losing the steps since the last checkpoint)",
            flush=True,
        )

    for sig in previous:
        signal.signal(sig, handler)
    return got, previous


def ignore_stop_signals(_worker_id):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a DataLoader worker: the main process stops the run


def check_batch_fits(cfg: TrainConfig, frames):
    """Fail fast when one batch cannot fit in memory (a typo like --batch-size=1000000 would otherwise
    decode frames for minutes and then be killed)."""
    sample = frames[0]
    per = sum(v.nbytes for v in sample.values() if isinstance(v, torch.Tensor))  # bytes of one sample
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if per * cfg.batch_size > total / 2:
        raise SystemExit(
            f"--batch-size={cfg.batch_size}: one batch of samples alone needs "
            f"{per * cfg.batch_size / 2**30:.1f} GiB, more than half of this machine's "
            f"{total / 2**30:.0f} GiB of memory; lower --batch-size (and raise --grad-accum)"
        )


@torch.no_grad()
def validate(model, val_loader, cfg, device, amp, picks: list | None = None):
    """Mean flow-matching loss on held-out episodes, with fixed noise/time so runs are comparable.
    picks: when a list, each batch's routed experts (B, k) are appended to it (the usage histogram)."""
    model.eval()
    g, losses = torch.Generator().manual_seed(1234), []
    for i, batch in zip(range(cfg.val_batches), val_loader):
        B, H = batch["action"].shape[:2]
        noise = torch.randn(B, H, model.config.max_action_dim, generator=g)
        t = fm.sample_time(B, generator=g)  # (B,) the training distribution, Beta(1.5, 1) * 0.999 + 0.001
        with amp:
            out = model(batch, noise.to(device), t.to(device))
        losses.append(out["fm_loss"].item())
        if picks is not None and out["routing"] is not None:
            picks.append(out["routing"].indices.cpu())  # (B, k)
    model.train()
    return float(np.mean(losses))


PRESET_DEFAULTS = {n: TINY_DEFAULTS if is_tiny(n) else PUBLISHED_DEFAULTS.get(n, {}) for n in PRESETS}
CKPT_NAMES = ("ckpt", "ckpt.incoming", "ckpt.old")


def backbone_from_init(cfg: TrainConfig, argv) -> TrainConfig:
    """--init-from's checkpoint fixes the backbone: without --backbone the run takes the checkpoint's (and its
    preset's defaults); a --backbone that differs is refused (it would name and record the wrong network)."""
    found = backbone_of(cfg.init_from) if cfg.init_from else None
    if found is None or found == cfg.backbone:
        return cfg
    if "backbone" in cli.parse_overrides(TrainConfig, argv)[0]:
        raise SystemExit(
            f"--backbone={cfg.backbone}, but --init-from={cfg.init_from} is a {found!r} checkpoint: "
            f"pass --backbone={found} (or leave --backbone out), or another --init-from"
        )
    print(f"--init-from={cfg.init_from} is a {found!r} checkpoint: --backbone={found}")
    return cli.parse(TrainConfig, [*argv, f"--backbone={found}"], presets=PRESET_DEFAULTS)


def open_tracker(cfg: TrainConfig, run: Path, rank: int) -> Tracker:
    """The run's Tracker (tracking.py): wandb / TensorBoard on rank 0 when asked for, else one that does
    nothing."""
    on = rank == 0
    return Tracker(run, run.name, asdict(cfg), wandb=cfg.wandb and on, tensorboard=cfg.tensorboard and on)


def track_validation(tracker: Tracker, step: int, val_loss: float, picks: list, num_experts: int):
    """The validation loss, and with experts the histogram of the validation batches' routed experts."""
    tracker.log(step, {"val_fm_loss": val_loss})
    if num_experts and picks:
        tracker.log_histogram(
            step, "val_expert_usage", torch.bincount(torch.cat(picks).flatten(), minlength=num_experts)
        )


def main(argv):
    cfg = cli.parse(TrainConfig, argv, presets=PRESET_DEFAULTS, doc=__doc__)
    check_config(cfg)
    cli.parse_map(cfg.rename_map, "rename-map")  # its format, before any work
    rank = int(os.environ.get("RANK", 0))
    _lock = None  # rank 0 owns the run folder (fileio.lock_folder) until this process ends
    if cfg.resume:
        run = Path(cfg.resume)
        if run.name in CKPT_NAMES and not (run / "ckpt").exists() and (run / "train_state.pt").is_file():
            print(f"--resume {run} is a run's checkpoint: resuming its run, {run.parent}")
            run = run.parent
        if rank == 0 and run.is_dir():  # before find_checkpoint, which deletes stale temp folders
            _lock = fileio.lock_folder(run)
        ckpt, state = find_checkpoint(run)
        given = cli.parse_overrides(TrainConfig, argv)[0]
        allowed = {k: v for k, v in given.items() if k in RESUME_OVERRIDES}
        saved = {
            **asdict(TrainConfig()),
            **state["config"],
        }  # a run saved before a field existed: its default
        changed = [k for k, v in given.items() if k not in allowed and k != "resume" and saved[k] != v]
        if changed:
            raise SystemExit(
                f"--resume uses the run's saved config, but {changed} differ from it; only "
                f"{RESUME_OVERRIDES} may change"
            )
        cfg = TrainConfig(
            **{**state["config"], "stop_at": 0, "max_minutes": 0.0, **allowed, "resume": str(run)}
        )
        check_config(cfg)
        if 0 < cfg.stop_at <= state["step"]:
            raise SystemExit(
                f"--stop-at={cfg.stop_at}, but {run} is already at step {state['step']}: choose a "
                f"later step (up to --steps={cfg.steps}) or leave --stop-at out"
            )
        if (
            state["step"] >= cfg.steps
        ):  # also a kill during the last save: nothing left to do, and that is success
            if int(os.environ.get("RANK", 0)) == 0:
                fileio.recover(run / "ckpt")  # a save cut short: its complete copy becomes ckpt
                ckpt = run / "ckpt"
            print(
                f"{run} is finished: step {state['step']}/{cfg.steps}, nothing to resume; its policy is "
                f"{ckpt} (to train longer, start a new run with --init-from={ckpt})"
            )
            return
    elif cfg.steps == 0:
        print("--steps=0: nothing to train")
        return
    else:
        cfg = backbone_from_init(cfg, argv)
    if not cfg.resume:
        run = Path(cfg.out_dir) / (
            cfg.run_name
            or (f"{cfg.backbone}-moe{cfg.num_experts}" if cfg.num_experts else f"{cfg.backbone}-dense")
        )
        try:  # before the dataset and the model: an unwritable output folder is a flag error
            run.mkdir(parents=True, exist_ok=True)
            probe = run / f".write-test.{os.getpid()}"
            probe.write_text("")
            probe.unlink()
        except OSError as e:
            raise SystemExit(
                f"cannot write the run folder {run} ({e.strerror or e}): choose a writable --out-dir"
            )
        if rank == 0:
            _lock = fileio.lock_folder(run)
            if fileio.newest_complete(run / "ckpt") is not None:  # a new run would overwrite its checkpoint
                raise SystemExit(
                    f"{run} already holds a run's checkpoint: continue it with python train.py "
                    f"--resume {run}, or choose another --run-name (or --out-dir)"
                )
    ddp = "RANK" in os.environ
    world = int(os.environ["WORLD_SIZE"]) if ddp else 1
    if ddp:
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = cli.pick_device(cfg.device)
    if device.startswith("cuda"):
        torch.cuda.set_device(device)
    amp = cli.autocast(device, cfg.dtype)  # bf16 autocast or none; the weights stay fp32 for the optimiser
    if cfg.threads:  # tiny models gain nothing from more threads, and on a busy machine each op stalls
        torch.set_num_threads(cfg.threads)  # on the slowest thread (seen: 0.28 s/step with 1, 9 s with 2)
    torch.manual_seed(cfg.seed)

    try:  # the dataset's widths pick the policy's; then only the policy's cameras are read
        info = read_json(resolve_dataset(cfg.dataset) / "meta" / "info.json", DatasetError, CORRUPT)
        if not {"observation.state", "action"} <= set(info.get("features", {})):
            raise DatasetError(f"{cfg.dataset}/meta/info.json lists no observation.state and action features")
        policy = fast.enable(
            build(cfg, info["features"])
        )  # the fast drop-ins (fast/): the same maths, faster
        ds = LeRobotDataset(
            cfg.dataset,
            chunk_size=policy.config.chunk_size,
            image_keys=policy.config.image_keys,
            rename_map=cli.parse_map(cfg.rename_map, "rename-map"),
            state_dim=policy.config.state_dim,
            action_dim=policy.config.action_dim,
        )
        stats = ds.stats  # refused here when non-finite
    except DatasetError as e:
        hub = not Path(cfg.dataset).exists() and str(cfg.dataset).count("/") == 1
        raise SystemExit(
            f"dataset error: {e}"
            + (
                "\nOffline? Train on local demonstrations instead: `bash quickstart.sh` records them "
                "and trains --backbone smolvla-tiny on outputs/quickstart/demos (or: python train.py "
                "--backbone smolvla-tiny --dataset=outputs/quickstart/demos)"
                if hub
                else ""
            )
        )
    except (
        FileNotFoundError,
        RuntimeError,
        ValueError,
        KeyError,
    ) as e:  # checkpoint.py's errors for --init-from,
        # the policy's for options that do not fit the dataset (--delta-action-dims wider than its state)
        raise SystemExit(
            f"--init-from={cfg.init_from}: {e}" if cfg.init_from else f"cannot build the policy: {e}"
        )
    policy.set_normalization(stats)  # the dataset's stats, saved with every checkpoint
    train_ds, val_ds = ds.split(cfg.val_fraction, seed=cfg.seed)
    policy.to(device).train()
    if (
        device.startswith("cuda") and cfg.dtype != "fp32"
    ):  # frozen weights need no fp32 master copy under bf16
        for p in (
            policy.parameters()
        ):  # autocast: bf16 halves them (pi0: 11.7 -> 5.8 GB), as lerobot keeps its VLMs
            if not p.requires_grad:
                p.data = p.data.to(torch.bfloat16)
    params = [p for p in policy.parameters() if p.requires_grad]
    # fused: one kernel over every tensor, not a loop of small ops; the same update rule. Measured on 2 CPU
    # cores: 6.2 -> 2.0 ms of the offline recipe's ~72 ms MoE step, 296 -> 77 ms at the real expert's 100M
    # weights
    opt = torch.optim.AdamW(
        params, lr=cfg.lr, betas=(0.9, 0.95), eps=1e-8, weight_decay=cfg.weight_decay, fused=True
    )
    gen = torch.Generator().manual_seed(cfg.seed + 1)  # noise and flow time, independent of the loaders
    start = 0
    if cfg.resume:
        try:  # what training changed; build() already loaded the base (init_from) once
            load_weights(policy, ckpt)
        except (FileNotFoundError, RuntimeError, ValueError, KeyError) as e:
            raise SystemExit(f"--resume {run}: its checkpoint does not load: {e}")
        opt.load_state_dict(state["optimizer"])
        gen.set_state(state["noise_rng"])
        torch.set_rng_state(state["torch_rng"])
        start = state["step"]
        print(f"resumed {run} at step {start}")
    model = (
        torch.nn.parallel.DistributedDataParallel(
            policy, device_ids=[device] if device.startswith("cuda") else None
        )
        if ddp
        else policy
    )

    n_train = sum(p.numel() for p in params)
    n_all = sum(p.numel() for p in policy.parameters())
    eff = cfg.batch_size * cfg.grad_accum * world
    if rank == 0:
        print(
            f"run {run} | train {len(train_ds)} frames / {len(train_ds.episode_ids)} episodes, val "
            f"{len(val_ds) if val_ds else 0} frames | device {device} x{world}"
        )
        print(
            f"params: trainable {n_train:,} / {n_all:,} (frozen {n_all - n_train:,}) | experts "
            f"{cfg.num_experts} x rank {cfg.lora_rank}, top-{cfg.top_k} | effective batch {eff}"
        )
        (run / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2))
        # the held-out episodes, for analysis/alignment.py (which refuses a dataset with another fingerprint)
        (run / "split.json").write_text(
            json.dumps(
                {
                    "dataset": cfg.dataset,
                    "val_fraction": cfg.val_fraction,
                    "seed": cfg.seed,
                    "episodes": len(ds.episode_ids),
                    "fingerprint": ds.fingerprint(),
                    "train_episodes": train_ds.episode_ids,
                    "val_episodes": val_ds.episode_ids if val_ds else [],
                }
            )
        )

    frames = (
        ResizedFrames(train_ds, lambda im: resize_with_pad(im, policy.config.image_size))
        if cfg.cache_frames
        else train_ds
    )
    loader = torch.utils.data.DataLoader(
        frames,
        batch_sampler=BatchStream(
            len(train_ds),
            cfg.batch_size,
            cfg.seed,
            start * cfg.grad_accum,
            rank,
            world,
            cfg.fixed_batch,
            suite_balanced_pool(train_ds) if cfg.balance_suites else None,
        ),
        num_workers=cfg.num_workers,
        persistent_workers=cfg.num_workers > 0,
        pin_memory=device.startswith("cuda"),
        worker_init_fn=ignore_stop_signals,
    )  # Ctrl-C reaches the whole process group: the main process decides
    val_loader = (
        torch.utils.data.DataLoader(val_ds, batch_size=cfg.batch_size, shuffle=False, num_workers=0)
        if val_ds and cfg.val_every
        else None
    )
    check_batch_fits(cfg, frames)
    batches = iter(loader)
    bar = tqdm(
        total=cfg.steps, initial=start, disable=rank != 0 or not sys.stdout.isatty(), dynamic_ncols=True
    )
    log = open(run / "log.jsonl", "a") if rank == 0 else None
    tracker = open_tracker(cfg, run, rank)
    window = []
    t_start = t0 = time.time()
    done = start
    failed = None
    # SIGINT (Ctrl-C) / SIGTERM (a scheduler's preemption): stop checkpointed
    signalled, previous_handlers = catch_stop_signals()
    for step in range(start, cfg.steps):
        lr = get_lr(step, cfg)
        for group in opt.param_groups:
            group["lr"] = lr
        sums = {"loss": 0.0, "fm_loss": 0.0, "lb_loss": 0.0}
        for micro in range(cfg.grad_accum):
            batch = next(batches)
            B, H = batch["action"].shape[:2]
            if cfg.fixed_batch:
                gen.manual_seed(cfg.seed + 1)
            # Noise and time for the whole global batch, this rank's rows (BatchStream's rank::world slice):
            # a DDP run sees exactly the samples, noise and time of one process with the world's batch.
            noise = torch.randn(B * world, H, policy.config.max_action_dim, generator=gen)[rank::world].to(
                device
            )
            t = fm.sample_time(B * world, generator=gen)[rank::world].to(
                device
            )  # (B,) Beta(1.5, 1) * 0.999 + 0.001
            if cfg.random_shift > 0:  # offsets drawn after noise and time: a run without it keeps its stream
                for k in policy.config.image_keys:
                    pad = round(cfg.random_shift * batch[k].shape[-1])
                    offsets = torch.randint(0, 2 * pad + 1, (B * world, 2), generator=gen)[
                        rank::world
                    ]  # (B, 2) dy, dx
                    batch[k] = random_shift(batch[k], pad, offsets)  # (B, 3, S, S)
            sync = nullcontext() if not ddp or micro == cfg.grad_accum - 1 else model.no_sync()
            with sync, amp:
                out = model(batch, noise, t)
                loss = out["loss"]
                if (
                    ddp
                ):  # DDP averages gradients over ranks; weighting each rank's masked mean by its share of
                    # valid steps makes that average the gradient of the global masked mean (L_LB stays per
                    # rank)
                    n = (~batch["action_is_pad"]).sum().to(device, torch.float32)
                    n_all = n.clone()
                    torch.distributed.all_reduce(n_all)
                    fm_weighted = out["fm_loss"] * (world * n / n_all)
                    loss, out["fm_loss"] = loss - out["fm_loss"] + fm_weighted, fm_weighted
                (loss / cfg.grad_accum).backward()
            logged = torch.stack([loss.detach(), out["fm_loss"].detach(), out["lb_loss"].detach()])
            if ddp:  # the logged losses are the global batch's, not rank 0's
                torch.distributed.all_reduce(logged)
                logged /= world
            for k, v in zip(sums, logged.tolist()):
                sums[k] += v / cfg.grad_accum
            if (
                out["routing"] is not None
            ):  # the global batch's decisions, every rank's, for the routing stats
                idx = out["routing"].indices.detach()  # (B, k)
                if ddp:
                    parts = [torch.empty_like(idx) for _ in range(world)]
                    torch.distributed.all_gather(parts, idx)
                    idx = torch.cat(parts)  # (B * world, k)
                window.append(idx.cpu())
        if not all(math.isfinite(v) for v in sums.values()):  # every rank sees the same (all-reduced) sums
            last = fileio.newest_complete(run / "ckpt")
            failed = f"step {step}: non-finite loss {sums}; stopping. " + (
                f"The last good checkpoint is {last}; start a new run from it with a lower lr: "
                f"--init-from={last} --lr=..."
                if last
                else "No checkpoint was saved yet: rerun with a lower --lr"
            )
            break
        norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip).item()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if rank == 0 and (step % cfg.log_every == 0 or step == cfg.steps - 1):
            dt = (time.time() - t0) / (1 if step == start else min(cfg.log_every, step - start))
            rec = {
                "step": step,
                **sums,
                "lr": lr,
                "grad_norm": norm,
                "dt_ms": 1000 * dt,
                "samples_per_s": eff / dt,
            }
            if window:
                rec.update(routing_stats(torch.cat(window), cfg.num_experts))
            line = (
                f"step {step:05d}/{cfg.steps} | loss {sums['fm_loss']:.4f} | lb {sums['lb_loss']:.3f} "
                f"| lr {lr:.1e} | norm {norm:.2f} | dt {1000 * dt:.0f}ms | samples/s {eff / dt:.1f}"
            )
            if window:
                line += (
                    f" | experts {rec['experts_used']}/{cfg.num_experts} H {rec['route_entropy']:.2f} "
                    f"max {rec['max_share']:.2f}"
                )
            bar.write(line) if not bar.disable else print(line, flush=True)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            tracker.log(step, rec)
            window, t0 = [], time.time()
        done = step + 1
        if val_loader is not None and rank == 0 and (done % cfg.val_every == 0 or done == cfg.steps):
            picks = []
            v = validate(policy, val_loader, cfg, device, amp, picks)
            print(f"step {done:05d} | val fm_loss {v:.4f}", flush=True)
            log.write(json.dumps({"step": done, "val_fm_loss": v}) + "\n")
            log.flush()  # on disk before this step's checkpoint: its model card reads the last losses
            track_validation(tracker, done, v, picks, cfg.num_experts)
        stop = (
            done == cfg.stop_at
            or (cfg.max_minutes > 0 and time.time() - t_start > 60 * cfg.max_minutes)
            or bool(signalled)
        )
        if ddp:  # every rank must stop at the same step (a signal or the clock may reach one rank first)
            flag = torch.tensor(float(stop), device=device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            stop = bool(flag.item())
        if rank == 0 and (done % cfg.save_every == 0 or done == cfg.steps or stop):
            save_checkpoint(run, policy, opt, done, cfg, gen, tasks=libero_tasks(ds.info))
        bar.update(1)
        if stop:
            why = signal.Signals(signalled[0]).name if signalled else "--stop-at / --max-minutes"
            print(
                f"stopped at step {done} ({why}), checkpointed; continue with: "
                f"python train.py --resume {run}",
                flush=True,
            )
            break
    bar.close()
    tracker.finish()
    for sig, handler in previous_handlers.items():
        signal.signal(sig, handler)
    if rank == 0 and done == cfg.steps:
        print(f"done: {run / 'ckpt'} (python eval_libero.py --policy={run / 'ckpt'})")
    if (
        ddp
    ):  # the DDP wrapper goes first: were its Reducer the process group's last owner, the group's destructor
        # would join gloo's worker threads holding the GIL, which a worker needs to free its last finished
        # work (a deadlock at exit, 1 run in ~20 at torch 2.13). `pg`'s Python holder frees the group with the
        # GIL released.
        pg = torch.distributed.group.WORLD
        del model
        torch.distributed.destroy_process_group()
        del pg
    if failed:
        raise SystemExit(failed)
    if signalled:  # the shell's convention for a process ended by a signal: 128 + its number (130, 143)
        raise SystemExit(128 + signalled[0])


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except KeyboardInterrupt:  # Ctrl-C before the first step (the loop itself stops checkpointed)
        print("interrupted before training started: nothing was trained or saved", file=sys.stderr)
        sys.exit(130)
