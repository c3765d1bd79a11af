"""The offline experiment, one resumable command: scripted demonstrations -> MoE and dense trained with
identical optimisation from the same seed -> closed-loop LIBERO evaluation on the fixed init states ->
expert/skill alignment on the held-out demonstrations and on a test set recorded after training ->
docs/offline_results.json and docs/ figures.

    MUJOCO_GL=egl python experiments/offline.py --preset=cpu-long  # the CPU recipe (see docs/offline.md)
    MUJOCO_GL=egl python experiments/offline.py --preset=mini      # the reduced scale measured on a shared CPU
    MUJOCO_GL=egl python experiments/offline.py --preset=gpu       # a larger preset where a GPU is free
    nohup nice -n 19 python experiments/offline.py --preset=mini > runs/offline-mini.log 2>&1 &  # background

Resume: run the same command again. Each stage skips what is complete: demos.py keeps its staged
episodes, train.py resumes from its last checkpoint (or is skipped at its final step), eval_libero.py
skips finished episodes, alignment and analysis rerun only when their outputs are older than their
inputs. --stages=demos,train picks stages; --publish=false keeps docs/ untouched. Publishing refuses a tree
with uncommitted changes to tracked files; --allow-dirty publishes to *_dirty names instead.

Two task sets: `demo_sets` trains both policies (competence tasks + tasks where skill and time come
apart); `eval_sets` are evaluated closed loop (fixed init states 0..trials-1, eval_libero's protocol).
Alignment reads the held-out episodes from the MoE run's split.json and is reported per suite.
"""

import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "experiments")]  # the project's modules, and publish.py beside this file

import cli  # noqa: E402

PY = sys.executable


@dataclass
class RecipeConfig:
    preset: str = "mini"  # mini | cpu | gpu: the values below are the preset's unless given
    out: str = ""  # run folder; default runs/offline-<preset>
    demo_sets: str = "libero_10:0,7:6;libero_object:0,1:4"  # suite:tasks:demos per task; ';' between sets
    eval_sets: str = "libero_object:0,1:10"  # suite:tasks:trials (fixed init states 0..trials-1)
    backbone: str = "smolvla-tiny"  # train.py --backbone: the random-init CPU-sized policy
    train: str = "all"  # train.py --train: all (the random-init VLM learns too) | expert (VLM frozen)
    num_experts: int = 4  # E of the MoE run (the dense run: 0); top-1
    router_sees_action: bool = False  # the MoE's router also sees the noised chunk a_t and time t (paper Fig. 1)
    router_input: str = "context"  # the MoE's router input: context (eq. 2) | state (the state alone: an ablation)
    steps: int = 4000  # optimiser steps, both runs
    batch_size: int = 8
    lr: float = 5e-4
    warmup_steps: int = 100
    val_fraction: float = 0.25  # held-out episodes: validation loss and alignment
    seed: int = 0  # one seed for both runs: init, data order, noise
    random_shift: float = 0.0  # train.py --random-shift: images translated by up to this fraction of their width
    balance_suites: bool = False  # train.py --balance-suites (both runs): each demo suite about equally often
    n_action_steps: int = 10  # chunk actions executed before replanning (eval and alignment alike)
    threads: int = 1  # torch threads per training process (the two trainings run side by side)
    workers: int = 2  # simulator processes for the demos; each of the two side-by-side evaluations gets half
    keep_every: int = 0  # training keeps the policy every N steps; the curve stage evaluates each (learning curve)
    curve_trials: int = 2  # init states 0..curve_trials-1 per task for each kept policy (the final one: `eval_sets`)
    bf16_trials: int = 0  # init states per task for the final policies in bf16 (paired with fp32); 0 = curve_trials
    curve_runs: str = "moe,dense"  # the runs whose kept policies (and final one in bf16) the curve stage evaluates
    eval_max_steps: int = 0  # policy steps per evaluation episode; 0 = the suite's budget (smoke runs lower it)
    device: str = "auto"
    test_sets: str = ""  # demo sets recorded after training, other placements, every episode held out (alignment)
    stages: str = "demos,train,eval,curve,align,testset,analyze,publish"
    publish: bool = True  # write docs/offline_results.json and docs/offline_<preset>_*.png
    allow_dirty: bool = False  # publish from a tree with uncommitted changes: to *_dirty files (else refused)


TEST_SEED_OFFSET = 500  # demos.py --seed of the test sets: placement seeds disjoint from the training demos
# (seed + attempt, attempts < 500), and alignment.py --episodes=test checks that no episode is shared

CPU_SCALE = dict(demo_sets="libero_object:all:12;libero_10:0,2,3,6,7:6", eval_sets="libero_object:all:10",
                 batch_size=16, curve_runs="moe", workers=2, threads=1)  # what the cpu presets share
PRESETS = {
    # what ran on the shared 2-core machine (5 jobs on it): a scale check, not the target
    "mini": dict(train="expert"),
    # the CPU recipe: cpu-shift trained twice as long (its curve still rose at 15000); MoE 68/100, dense 66/100;
    # demos + trainings + eval ~2 h here
    "cpu-long": dict(CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6", random_shift=0.0625),
    # cpu-long with the router of the paper's Fig. 1, which also sees the noised chunk a_t and t (the MoE run only:
    # the dense run is cpu-long's, same flags)
    "cpu-long-sees": dict(CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6",
                          random_shift=0.0625, router_sees_action=True),
    # cpu-long with a router that sees the normalised state alone (an ablation: what the VLM features add or cost)
    "cpu-long-state": dict(CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6",
                           random_shift=0.0625, router_input="state"),
    # cpu-long-state with 8 experts: does its catch-all expert split? (the baselines' k follows E)
    "cpu-long-state8": dict(CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6",
                            random_shift=0.0625, router_input="state", num_experts=8),
    # cpu-long-state trained on a suite-balanced stream (both runs: the dense one is its own): libero_10's 30 demos
    # (34% of the frames) drawn twice per epoch, about half of the batches. Its test is whether the expert the
    # state router gives libero_10 (alignment's oracle: the best fit on its chunks) splits into skill experts
    "cpu-long-state-bal": dict(CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6",
                               random_shift=0.0625, router_input="state", balance_suites=True),
    # cpu-long-state with libero_10 as the larger share of *different* demonstrations: 18 per task (90, ~59% of the
    # frames) instead of 6 (34%). Its test: whether the majority suite gets skill experts (as libero_object did).
    # Memory: its 5.5 GB of PNGs are held by each training, plus the 3.8 GB frame cache (data.read_parquet reads by
    # row group: the load peaked at 12.3 GB when it read the whole file at once, and one of two trainings was OOM-killed)
    "cpu-long-state-l10": dict(CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6",
                               random_shift=0.0625, router_input="state",
                               demo_sets="libero_object:all:12;libero_10:0,2,3,6,7:18"),
    # cpu-long-state-l10 with the paper's context router (eq. 2: pooled prefix || W_s s): the same data, dense run
    # and test set, so it can reuse that run's folders (docs/offline.md: "The context router at this mix": AMI 0.166)
    "cpu-long-l10": dict(CPU_SCALE, steps=30000, keep_every=10000, test_sets="libero_10:0,2,3,6,7:6",
                         random_shift=0.0625, demo_sets="libero_object:all:12;libero_10:0,2,3,6,7:18"),
    # its predecessor: cpu + random-shift augmentation (DrQ, up to 4 px of the 64 px input) and 15000 steps
    # (libero_object: MoE 50/100, dense 46/100; cpu: 37/100, 18/100)
    "cpu-shift": dict(CPU_SCALE, steps=15000, keep_every=5000, test_sets="libero_10:0,2,3,6,7:6", random_shift=0.0625),
    # and its predecessor: 10 libero_object tasks x 12 demos for competence, the five libero_10 tasks the expert
    # solves every time (two objects, or stove + pot, drawer + close) for alignment; 10 init states per task;
    # the whole policy trained (its VLM is random-init: frozen, it would only pass on random features)
    "cpu": dict(CPU_SCALE, steps=10000, keep_every=5000, test_sets="libero_10:0,2,3,6,7:6"),
    # the first run at this scale (2026-12-17, docs/offline_cpu-frozen_*): the random VLM frozen, 12000 steps
    "cpu-frozen": dict(CPU_SCALE, train="expert", steps=12000, keep_every=4000),
    # one GPU: more demos and steps, and libero_10 evaluated too (simulation stays on the CPU)
    "gpu": dict(demo_sets="libero_object:all:30;libero_10:0,2,3,6,7:20",
                eval_sets="libero_object:all:20;libero_10:0,2,3,6,7:10", steps=20000, batch_size=32,
                workers=8, threads=0, lr=3e-4, warmup_steps=500),
}


def parse_sets(spec):
    """ "suite:tasks:n;..." -> [(suite, tasks, n)]"""
    out = []
    for part in filter(None, spec.split(";")):
        bits = part.split(":")
        if len(bits) != 3:
            raise SystemExit(f"{part!r}: a set is suite:tasks:count, e.g. libero_object:0-4:10")
        out.append((bits[0], bits[1], int(bits[2])))
    return out


def run(cmd, log):
    """Run a stage's command (logged, its output appended to log); a failure stops the recipe."""
    print("$ " + " ".join(cmd), flush=True)
    with open(log, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        rc = subprocess.call(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    if rc:
        raise SystemExit(f"stage failed (exit {rc}): {' '.join(cmd)}; see {log}; rerun to resume")


def newer(outputs, inputs):
    """All outputs exist and none is older than any input."""
    outs = [Path(p) for p in outputs]
    if not all(p.exists() for p in outs):
        return False
    ins = [Path(p).stat().st_mtime for p in inputs if Path(p).exists()]
    return min(p.stat().st_mtime for p in outs) >= max(ins, default=0)


# ------------------------------------------------------------------------------ stages
def stage_demos(c, out, log):
    return record(c, parse_sets(c.demo_sets), out / "demos", c.seed)


def record(c, sets, path, seed):
    """One dataset from demo sets: each set is recorded into one shared staging area (resumable), then the
    dataset is assembled from all of it."""
    import demos
    import libero_env as le

    dc = demos.DemoConfig(suites=tuple(s for s, _, _ in sets), episodes=max(n for _, _, n in sets), out=str(path),
                          workers=c.workers, seed=seed)
    staging = str(path) + "_staging"
    os.makedirs(staging, exist_ok=True)
    keys, per_task, t0 = [], {}, time.time()
    for suite, tasks, n in sets:
        ks = [(suite, t) for t in cli.parse_ids(tasks, le.get_suite(suite).get_num_tasks())]
        keys += ks
        per_task.update({k: n for k in ks})  # a set's count, also where more are staged (an earlier, larger run)
        demos.generate(demos.DemoConfig(**{**asdict(dc), "episodes": n}), {k: range(n * dc.max_attempts) for k in ks}, staging)
    summary = demos.report(dc, keys, staging, time.time() - t0)
    picked = []  # what assemble writes: the first per_task staged successes of each task
    for suite, t in keys:
        ok = sorted(f.stem for f in Path(staging).glob(f"{suite}_task{t:02d}_seed*.npz") if not f.name.endswith(".tmp.npz"))
        picked += ok[:per_task[(suite, t)]]
    info = path / "meta" / "info.json"
    if not info.exists() or json.loads(info.read_text()).get("episode_sources") != picked:
        demos.assemble(dc, keys, staging, summary, per_task)
    return summary


def train_cmd(c, out, name, num_experts):
    run_dir = out / name
    moe_flags = ["--router-sees-action"] * c.router_sees_action + [f"--router-input={c.router_input}"]
    state = run_dir / "ckpt" / "train_state.pt"
    if state.exists():
        import torch

        if torch.load(state, weights_only=False)["step"] >= c.steps:
            return None  # finished
        return [PY, "train.py", f"--resume={run_dir}"]
    return [PY, "train.py", f"--backbone={c.backbone}", f"--train={c.train}", f"--dataset={out / 'demos'}",
            f"--num-experts={num_experts}", "--top-k=1", f"--steps={c.steps}", f"--batch-size={c.batch_size}",
            f"--lr={c.lr}", f"--warmup-steps={c.warmup_steps}", f"--random-shift={c.random_shift}",
            f"--val-fraction={c.val_fraction}", "--val-every=250", "--save-every=250", f"--keep-every={c.keep_every}",
            "--log-every=50", f"--seed={c.seed}", f"--threads={c.threads}", f"--device={c.device}", f"--out-dir={out}",
            f"--run-name={name}"] + ["--balance-suites"] * c.balance_suites + (moe_flags if num_experts else [])


def stage_train(c, out, log):
    """MoE and dense side by side (one core each at --threads=1): same flags but the FFN."""
    cmds = {name: train_cmd(c, out, name, e) for name, e in (("moe", c.num_experts), ("dense", 0))}
    procs = {}
    for name, cmd in cmds.items():
        if cmd:
            print("$ " + " ".join(cmd), flush=True)
            procs[name] = subprocess.Popen(cmd, cwd=ROOT, stdout=open(out / f"train_{name}.log", "a"), stderr=subprocess.STDOUT)
    bad = [n for n, p in procs.items() if p.wait()]
    if bad:
        raise SystemExit(f"training {bad} failed; see {[str(out / f'train_{n}.log') for n in bad]}; rerun to resume")


def eval_jobs(c, out):
    for name in ("moe", "dense"):
        for suite, tasks, trials in parse_sets(c.eval_sets):
            res = out / "eval" / f"{name}_{suite}.jsonl"
            yield name, suite, tasks, trials, res


def curve_jobs(c, out):
    """The kept policies before the last step, each on the first eval set's tasks, init states 0..curve_trials-1;
    then the final policies in bf16 autocast on init states 0..bf16_trials-1 of those tasks (paired with their fp32
    results: bf16's effect)."""
    suite, tasks, _ = parse_sets(c.eval_sets)[0]
    runs = c.curve_runs.split(",")
    for name in runs:
        for snap in sorted((out / name / "snapshots").glob("step_*")):
            if int(snap.name[5:]) < c.steps:
                yield name, suite, tasks, c.curve_trials, out / "eval" / f"curve_{name}_{snap.name}_{suite}.jsonl", snap, []
    for name in runs:
        yield name, suite, tasks, c.bf16_trials or c.curve_trials, out / "eval" / f"bf16_{name}_{suite}.jsonl", out / name / "ckpt", ["--dtype=bf16"]


def stage_eval(c, out, log):
    evaluate(c, out, [(*job, out / job[0] / "ckpt", []) for job in eval_jobs(c, out)])


def stage_curve(c, out, log):
    evaluate(c, out, list(curve_jobs(c, out)))


def evaluate(c, out, jobs):
    import libero_env as le
    from analyze import read_results

    procs, failed = [], 0
    for name, suite, tasks, trials, res, policy, extra in jobs:
        if res.exists():
            done = {(e["task_id"], e["trial"]) for e in read_results(str(res))[1] if e["error"] is None}
            if len(done) >= len(cli.parse_ids(tasks, le.get_suite(suite).get_num_tasks())) * trials:
                continue
        cmd = [PY, "eval_libero.py", f"--policy={policy}", f"--suite={suite}", f"--tasks={tasks}",
               f"--trials={trials}", f"--n-action-steps={c.n_action_steps}", f"--workers={max(1, c.workers // 2)}",
               f"--device={c.device}", f"--out-dir={out / 'eval'}", f"--name={res.stem}", "--video=none"]
        cmd += extra + (["--resume"] if res.exists() else [])
        cmd += [f"--max-steps={c.eval_max_steps}"] if c.eval_max_steps else []
        print("$ " + " ".join(cmd), flush=True)  # MoE and dense of a set side by side
        procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=open(out / f"eval_{res.stem}.log", "a"), stderr=subprocess.STDOUT))
        if len(procs) == 2:
            failed += sum(p.wait() != 0 for p in procs)
            procs = []
    if failed + sum(p.wait() != 0 for p in procs):
        raise SystemExit(f"an evaluation failed; see {out}/eval_*.log; rerun to resume")


def stage_align(c, out, log):
    """Held-out episodes (the result), and the training episodes in-sample (a diagnostic, labelled so)."""
    for episodes, folder in (("val", "alignment"), ("train", "alignment_train")):
        align(c, out, log, out / "demos", episodes, folder)


def stage_testset(c, out, log):
    """`test_sets` recorded after training with other placements (demos.py seed + TEST_SEED_OFFSET), every
    episode held out: the alignment's size on the tasks where skill is not time, beyond the split's few."""
    if c.test_sets:
        record(c, parse_sets(c.test_sets), out / "demos_test", c.seed + TEST_SEED_OFFSET)
        align(c, out, log, out / "demos_test", "test", "alignment_test")


def align(c, out, log, dataset, episodes, folder):
    """alignment.py on the MoE run, dense features as a baseline; reruns only when older than its inputs."""
    inputs = [out / n / "ckpt" / "model.safetensors" for n in ("moe", "dense")] + [dataset / "meta" / "info.json"]
    if not newer([out / folder / "alignment.json"], inputs):
        run([PY, "alignment.py", f"--policy={out / 'moe' / 'ckpt'}", f"--dataset={dataset}", f"--episodes={episodes}",
             f"--dense={out / 'dense' / 'ckpt'}", f"--n-action-steps={c.n_action_steps}", f"--device={c.device}",
             f"--out={out / folder}"], log)


def stage_analyze(c, out, log):
    files = [str(r) for *_, r in eval_jobs(c, out)]
    if not newer([out / "analysis" / "summary.json"], files):
        run([PY, "analyze.py", f"--results={','.join(files)}", f"--out-dir={out / 'analysis'}"], log)


STAGES = {"demos": stage_demos, "train": stage_train, "eval": stage_eval, "curve": stage_curve, "align": stage_align,
          "testset": stage_testset, "analyze": stage_analyze}


def main(argv):
    c = cli.parse(RecipeConfig, argv, presets=PRESETS, doc=__doc__, preset_key="preset")
    out = Path(c.out or ROOT / "runs" / f"offline-{c.preset}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MUJOCO_GL", "egl")
    timing_path = out / "stage_seconds.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else {}
    if c.publish and "publish" in c.stages.split(","):
        from publish import record_suffix

        record_suffix(c.allow_dirty)  # a dirty tree is refused now, not after hours of stages (and again there)
    for name in c.stages.split(","):
        if name == "publish":
            if c.publish:
                from publish import publish

                publish(c, out, argv, timing)
            continue
        if name not in STAGES:
            raise SystemExit(f"unknown stage {name!r}; stages are {list(STAGES)} and publish")
        print(f"== {name}", flush=True)
        t0 = time.time()
        STAGES[name](c, out, out / "recipe.log")
        timing[name] = timing.get(name, 0.0) + time.time() - t0  # summed over resumed sessions
        timing_path.write_text(json.dumps(timing, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
