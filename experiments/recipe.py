"""The offline experiment's definition: its options and presets (RecipeConfig, PRESETS), the task sets, and
the evaluation jobs each preset implies. experiments/offline.py runs the stages, experiments/publish.py
writes what they measured; both read this file.
"""

from dataclasses import dataclass


@dataclass
class RecipeConfig:
    preset: str = "mini"  # mini | cpu | gpu: the values below are the preset's unless given
    out: str = ""  # run folder; default runs/offline-<preset>
    demo_sets: str = "libero_10:0,7:6;libero_object:0,1:4"  # suite:tasks:demos per task; ';' between sets
    eval_sets: str = "libero_object:0,1:10"  # suite:tasks:trials (fixed init states 0..trials-1)
    backbone: str = "smolvla-tiny"  # train.py --backbone: the random-init CPU-sized policy
    train: str = "all"  # train.py --train: all (the random-init VLM learns too) | expert (VLM frozen)
    num_experts: int = 4  # E of the MoE run (the dense run: 0); top-1
    router_sees_action: bool = (
        False  # the MoE's router also sees the noised chunk a_t and time t (paper Fig. 1)
    )
    router_input: str = (
        "context"  # the MoE's router input: context (eq. 2) | state (the state alone: an ablation)
    )
    steps: int = 4000  # optimiser steps, both runs
    batch_size: int = 8  # train.py --batch-size, both runs
    lr: float = 5e-4  # train.py --lr (peak), both runs
    warmup_steps: int = 100  # train.py --warmup-steps, both runs
    val_fraction: float = 0.25  # held-out episodes: validation loss and alignment
    seed: int = 0  # one seed for both runs: init, data order, noise
    random_shift: float = (
        0.0  # train.py --random-shift: images translated by up to this fraction of their width
    )
    balance_suites: bool = False  # train.py --balance-suites (both runs): each demo suite about equally often
    n_action_steps: int = 10  # chunk actions executed before replanning (eval and alignment alike)
    threads: int = 1  # torch threads per training process (the two trainings run side by side)
    workers: int = 2  # simulator processes for the demos; each of the two side-by-side evaluations gets half
    keep_every: int = (
        0  # training keeps the policy every N steps; the curve stage evaluates each (learning curve)
    )
    curve_trials: int = (
        2  # init states 0..curve_trials-1 per task for each kept policy (the final one: `eval_sets`)
    )
    bf16_trials: int = (
        0  # init states per task for the final policies in bf16 (paired with fp32); 0 = curve_trials
    )
    curve_runs: str = (
        "moe,dense"  # the runs whose kept policies (and final one in bf16) the curve stage evaluates
    )
    eval_max_steps: int = (
        0  # policy steps per evaluation episode; 0 = the suite's budget (smoke runs lower it)
    )
    device: str = "auto"  # train.py and eval_libero.py --device: auto = cuda > mps > cpu
    test_sets: str = (
        ""  # demo sets recorded after training, other placements, every episode held out (alignment)
    )
    stages: str = "demos,train,eval,curve,align,testset,analyze,publish"  # the stages to run, in this order
    publish: bool = True  # write experiments/results/<preset>[_seed<N>]/ (results.json, table.md, figures)
    allow_dirty: bool = False  # publish from a tree with uncommitted changes: to *_dirty files (else refused)


TEST_SEED_OFFSET = (
    500  # sim/demos.py --seed of the test sets: placement seeds disjoint from the training demos
)
# (seed + attempt, attempts < 500), and analysis/alignment.py --episodes=test checks that no episode is shared

CPU_SCALE = dict(
    demo_sets="libero_object:all:12;libero_10:0,2,3,6,7:6",
    eval_sets="libero_object:all:10",
    batch_size=16,
    curve_runs="moe",
    workers=2,
    threads=1,
)  # what the cpu presets share
PRESETS = {
    # what ran on the shared 2-core machine (5 jobs on it): a scale check, not the target
    "mini": dict(train="expert"),
    # the CPU recipe: cpu-shift trained twice as long (its curve still rose at 15000); MoE 68/100, dense
    # 66/100; demos + trainings + eval ~2 h here
    "cpu-long": dict(
        CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6", random_shift=0.0625
    ),
    # cpu-long with the router of the paper's Fig. 1, which also sees the noised chunk a_t and t (the MoE run
    # only: the dense run is cpu-long's, same flags)
    "cpu-long-sees": dict(
        CPU_SCALE,
        steps=30000,
        keep_every=10000,
        test_sets="libero_10:0,2,3,6,7:6",
        random_shift=0.0625,
        router_sees_action=True,
    ),
    # cpu-long with a router that sees the normalised state alone (an ablation: what the VLM features add or
    # cost)
    "cpu-long-state": dict(
        CPU_SCALE,
        steps=30000,
        keep_every=10000,
        test_sets="libero_10:0,2,3,6,7:6",
        random_shift=0.0625,
        router_input="state",
    ),
    # cpu-long-state with 8 experts: does its catch-all expert split? (the baselines' k follows E)
    "cpu-long-state8": dict(
        CPU_SCALE,
        steps=30000,
        keep_every=10000,
        test_sets="libero_10:0,2,3,6,7:6",
        random_shift=0.0625,
        router_input="state",
        num_experts=8,
    ),
    # cpu-long-state trained on a suite-balanced stream (both runs: the dense one is its own): libero_10's 30
    # demos
    # (34% of the frames) drawn twice per epoch, about half of the batches. Its test is whether the expert the
    # state router gives libero_10 (alignment's oracle: the best fit on its chunks) splits into skill experts
    "cpu-long-state-bal": dict(
        CPU_SCALE,
        steps=30000,
        keep_every=10000,
        test_sets="libero_10:0,2,3,6,7:6",
        random_shift=0.0625,
        router_input="state",
        balance_suites=True,
    ),
    # cpu-long-state with libero_10 as the larger share of *different* demonstrations: 18 per task (90, ~59%
    # of the frames) instead of 6 (34%). Its test: whether the majority suite gets skill experts (as
    # libero_object did). Memory: its 5.5 GB of PNGs are held by each training, plus the 3.8 GB frame cache
    # (data.read_parquet reads by row group: the load peaked at 12.3 GB when it read the whole file at once,
    # and one of two trainings was OOM-killed)
    "cpu-long-state-l10": dict(
        CPU_SCALE,
        steps=30000,
        keep_every=10000,
        test_sets="libero_10:0,2,3,6,7:6",
        random_shift=0.0625,
        router_input="state",
        demo_sets="libero_object:all:12;libero_10:0,2,3,6,7:18",
    ),
    # cpu-long-state-l10 with the paper's context router (eq. 2: pooled prefix || W_s s): the same data, dense
    # run and test set, so it can reuse that run's folders (docs/offline.md: "The context router at this mix":
    # AMI 0.166)
    "cpu-long-l10": dict(
        CPU_SCALE,
        steps=30000,
        keep_every=10000,
        test_sets="libero_10:0,2,3,6,7:6",
        random_shift=0.0625,
        demo_sets="libero_object:all:12;libero_10:0,2,3,6,7:18",
    ),
    # cpu-shift on the paper's main backbone: pi0-tiny (PaliGemma + Gemma expert at CPU size, 64 px, 16 tokens
    # per camera), the same demos, steps, evaluation and test set as cpu-shift's smolvla-tiny (issue 34,
    # docs/offline.md "pi0-tiny"); cpu-shift's 15000 steps, not cpu-long's 30000, to fit one session here
    "cpu-shift-pi0": dict(
        CPU_SCALE,
        steps=15000,
        keep_every=5000,
        test_sets="libero_10:0,2,3,6,7:6",
        random_shift=0.0625,
        backbone="pi0-tiny",
    ),
    # its predecessor: cpu + random-shift augmentation (DrQ, up to 4 px of the 64 px input) and 15000 steps
    # (libero_object: MoE 50/100, dense 46/100; cpu: 37/100, 18/100)
    "cpu-shift": dict(
        CPU_SCALE, steps=15000, keep_every=5000, test_sets="libero_10:0,2,3,6,7:6", random_shift=0.0625
    ),
    # and its predecessor: 10 libero_object tasks x 12 demos for competence, the five libero_10 tasks the
    # expert
    # solves every time (two objects, or stove + pot, drawer + close) for alignment; 10 init states per task;
    # the whole policy trained (its VLM is random-init: frozen, it would only pass on random features)
    "cpu": dict(CPU_SCALE, steps=10000, keep_every=5000, test_sets="libero_10:0,2,3,6,7:6"),
    # the first run at this scale (2026-12-17, experiments/results/cpu-frozen/): the random VLM frozen, 12000
    # steps
    "cpu-frozen": dict(CPU_SCALE, train="expert", steps=12000, keep_every=4000),
    # one GPU: more demos and steps, and libero_10 evaluated too (simulation stays on the CPU)
    "gpu": dict(
        demo_sets="libero_object:all:30;libero_10:0,2,3,6,7:20",
        eval_sets="libero_object:all:20;libero_10:0,2,3,6,7:10",
        steps=20000,
        batch_size=32,
        workers=8,
        threads=0,
        lr=3e-4,
        warmup_steps=500,
    ),
}

# cpu-shift-pi0 with the state-only router (issue 33: the interventions' second policy, beside the context
# router): the same demos, dense run and test set, so it can reuse cpu-shift-pi0's folders
PRESETS["cpu-shift-pi0-state"] = dict(PRESETS["cpu-shift-pi0"], router_input="state")


def parse_sets(spec):
    """ "suite:tasks:n;..." -> [(suite, tasks, n)]"""
    out = []
    for part in filter(None, spec.split(";")):
        bits = part.split(":")
        if len(bits) != 3:
            raise SystemExit(f"{part!r}: a set is suite:tasks:count, e.g. libero_object:0-4:10")
        out.append((bits[0], bits[1], int(bits[2])))
    return out


def eval_jobs(c, out):
    for name in ("moe", "dense"):
        for suite, tasks, trials in parse_sets(c.eval_sets):
            res = out / "eval" / f"{name}_{suite}.jsonl"
            yield name, suite, tasks, trials, res


def curve_jobs(c, out):
    """The kept policies before the last step, each on the first eval set's tasks, init states
    0..curve_trials-1; then the final policies in bf16 autocast on init states 0..bf16_trials-1 of those tasks
    (paired with their fp32 results: bf16's effect)."""
    suite, tasks, _ = parse_sets(c.eval_sets)[0]
    runs = c.curve_runs.split(",")
    for name in runs:
        for snap in sorted((out / name / "snapshots").glob("step_*")):
            if int(snap.name[5:]) < c.steps:
                yield (
                    name,
                    suite,
                    tasks,
                    c.curve_trials,
                    out / "eval" / f"curve_{name}_{snap.name}_{suite}.jsonl",
                    snap,
                    [],
                )
    for name in runs:
        yield (
            name,
            suite,
            tasks,
            c.bf16_trials or c.curve_trials,
            out / "eval" / f"bf16_{name}_{suite}.jsonl",
            out / name / "ckpt",
            ["--dtype=bf16"],
        )
