"""The offline experiment, one resumable command: scripted demonstrations -> MoE and dense trained with
identical optimisation from the same seed -> closed-loop LIBERO evaluation on the fixed init states ->
expert/skill alignment on the held-out demonstrations and on a test set recorded after training ->
experiments/results/<preset>[_seed<N>]/ (results.json, table.md, the figures).

    MUJOCO_GL=egl python -m experiments.offline --preset=cpu-long  # the CPU recipe (see docs/offline.md)
    MUJOCO_GL=egl python -m experiments.offline --preset=mini      # the reduced scale measured on a
                                                                   #   shared CPU
    MUJOCO_GL=egl python -m experiments.offline --preset=gpu       # a larger preset where a GPU is free
    nohup nice -n 19 python -m experiments.offline --preset=mini > runs/offline-mini.log 2>&1 &  # background

Resume: run the same command again. Each stage skips what is complete: sim/demos.py keeps its staged
episodes, train.py resumes from its last checkpoint (or is skipped at its final step), eval_libero.py
skips finished episodes, alignment and analysis rerun only when their outputs are older than their
inputs. --stages=demos,train picks stages; --publish=false keeps experiments/results/ untouched. Publishing
refuses a tree with uncommitted changes to tracked files; --allow-dirty publishes to *_dirty names instead.

Two task sets: `demo_sets` trains both policies (competence tasks + tasks where skill and time come
apart); `eval_sets` are evaluated closed loop (fixed init states 0..trials-1, eval_libero's protocol).
Alignment reads the held-out episodes from the MoE run's split.json and is reported per suite.
"""

import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path

import cli
from fileio import write_text
from experiments.recipe import (  # noqa: F401 (PRESETS, RecipeConfig: the recipe's names, read from here too)
    PRESETS,
    TEST_SEED_OFFSET,
    RecipeConfig,
    curve_jobs,
    eval_jobs,
    parse_sets,
)

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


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
    from sim import demos
    from sim import libero_env as le

    dc = demos.DemoConfig(
        suites=tuple(s for s, _, _ in sets),
        episodes=max(n for _, _, n in sets),
        out=str(path),
        workers=c.workers,
        seed=seed,
    )
    staging = str(path) + "_staging"
    os.makedirs(staging, exist_ok=True)
    keys, per_task, t0 = [], {}, time.time()
    for suite, tasks, n in sets:
        ks = [(suite, t) for t in cli.parse_ids(tasks, le.get_suite(suite).get_num_tasks())]
        keys += ks
        per_task.update(
            {k: n for k in ks}
        )  # a set's count, also where more are staged (an earlier, larger run)
        demos.generate(
            demos.DemoConfig(**{**asdict(dc), "episodes": n}),
            {k: range(n * dc.max_attempts) for k in ks},
            staging,
        )
    summary = demos.report(dc, keys, staging, time.time() - t0)
    picked = []  # what assemble writes: the first per_task staged successes of each task
    for suite, t in keys:
        ok = sorted(
            f.stem
            for f in Path(staging).glob(f"{suite}_task{t:02d}_seed*.npz")
            if not f.name.endswith(".tmp.npz")
        )
        picked += ok[: per_task[(suite, t)]]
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
    return (
        [
            PY,
            "train.py",
            f"--backbone={c.backbone}",
            f"--train={c.train}",
            f"--dataset={out / 'demos'}",
            f"--num-experts={num_experts}",
            "--top-k=1",
            f"--steps={c.steps}",
            f"--batch-size={c.batch_size}",
            f"--lr={c.lr}",
            f"--warmup-steps={c.warmup_steps}",
            f"--random-shift={c.random_shift}",
            f"--val-fraction={c.val_fraction}",
            "--val-every=250",
            "--save-every=250",
            f"--keep-every={c.keep_every}",
            "--log-every=50",
            f"--seed={c.seed}",
            f"--threads={c.threads}",
            f"--device={c.device}",
            f"--out-dir={out}",
            f"--run-name={name}",
        ]
        + ["--balance-suites"] * c.balance_suites
        + (moe_flags if num_experts else [])
    )


def stage_train(c, out, log):
    """MoE and dense side by side (one core each at --threads=1): same flags but the FFN."""
    cmds = {name: train_cmd(c, out, name, e) for name, e in (("moe", c.num_experts), ("dense", 0))}
    procs = {}
    for name, cmd in cmds.items():
        if cmd:
            print("$ " + " ".join(cmd), flush=True)
            procs[name] = subprocess.Popen(
                cmd, cwd=ROOT, stdout=open(out / f"train_{name}.log", "a"), stderr=subprocess.STDOUT
            )
    bad = [n for n, p in procs.items() if p.wait()]
    if bad:
        raise SystemExit(
            f"training {bad} failed; see {[str(out / f'train_{n}.log') for n in bad]}; rerun to resume"
        )


def stage_eval(c, out, log):
    evaluate(c, out, [(*job, out / job[0] / "ckpt", []) for job in eval_jobs(c, out)])


def stage_curve(c, out, log):
    evaluate(c, out, list(curve_jobs(c, out)))


def evaluate(c, out, jobs):
    from sim import libero_env as le
    from analysis.analyze import read_results

    procs, failed = [], 0
    for name, suite, tasks, trials, res, policy, extra in jobs:
        if res.exists():
            done = {(e["task_id"], e["trial"]) for e in read_results(str(res))[1] if e["error"] is None}
            if len(done) >= len(cli.parse_ids(tasks, le.get_suite(suite).get_num_tasks())) * trials:
                continue
        cmd = [
            PY,
            "eval_libero.py",
            f"--policy={policy}",
            f"--suite={suite}",
            f"--tasks={tasks}",
            f"--trials={trials}",
            f"--n-action-steps={c.n_action_steps}",
            f"--workers={max(1, c.workers // 2)}",
            f"--device={c.device}",
            f"--out-dir={out / 'eval'}",
            f"--name={res.stem}",
            "--video=none",
        ]
        cmd += extra + (["--resume"] if res.exists() else [])
        cmd += [f"--max-steps={c.eval_max_steps}"] if c.eval_max_steps else []
        print("$ " + " ".join(cmd), flush=True)  # MoE and dense of a set side by side
        procs.append(
            subprocess.Popen(
                cmd, cwd=ROOT, stdout=open(out / f"eval_{res.stem}.log", "a"), stderr=subprocess.STDOUT
            )
        )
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
    """`test_sets` recorded after training with other placements (sim/demos.py seed + TEST_SEED_OFFSET), every
    episode held out: the alignment's size on the tasks where skill is not time, beyond the split's few."""
    if c.test_sets:
        record(c, parse_sets(c.test_sets), out / "demos_test", c.seed + TEST_SEED_OFFSET)
        align(c, out, log, out / "demos_test", "test", "alignment_test")


def align(c, out, log, dataset, episodes, folder):
    """analysis/alignment.py on the MoE run, dense features as a baseline; reruns only when older than its
    inputs."""
    inputs = [out / n / "ckpt" / "model.safetensors" for n in ("moe", "dense")] + [
        dataset / "meta" / "info.json"
    ]
    if not newer([out / folder / "alignment.json"], inputs):
        run(
            [
                PY,
                "-m",
                "analysis.alignment",
                f"--policy={out / 'moe' / 'ckpt'}",
                f"--dataset={dataset}",
                f"--episodes={episodes}",
                f"--dense={out / 'dense' / 'ckpt'}",
                f"--n-action-steps={c.n_action_steps}",
                f"--device={c.device}",
                f"--out={out / folder}",
            ],
            log,
        )


def stage_analyze(c, out, log):
    files = [str(r) for *_, r in eval_jobs(c, out)]
    if not newer([out / "analysis" / "summary.json"], files):
        run(
            [PY, "-m", "analysis.analyze", f"--results={','.join(files)}", f"--out-dir={out / 'analysis'}"],
            log,
        )


STAGES = {
    "demos": stage_demos,
    "train": stage_train,
    "eval": stage_eval,
    "curve": stage_curve,
    "align": stage_align,
    "testset": stage_testset,
    "analyze": stage_analyze,
}


def timed(name, timing, path, stage, every=60.0):
    """Run stage(), adding its seconds to timing[name] (summed over resumed sessions) and writing them to path
    every `every` seconds while it runs, so a driver killed inside a stage loses at most that much of it."""
    base, t0, done = timing.get(name, 0.0), time.time(), threading.Event()

    def save():
        timing[name] = base + time.time() - t0
        write_text(path, json.dumps(timing, indent=1))

    def tick():
        while not done.wait(every):
            save()

    ticker = threading.Thread(target=tick, daemon=True)
    ticker.start()
    try:
        stage()
    finally:  # a failed stage's seconds were spent too: a resumed run adds to them
        done.set()
        ticker.join()
        save()


def main(argv):
    c = cli.parse(RecipeConfig, argv, presets=PRESETS, doc=__doc__, preset_key="preset")
    out = Path(c.out or ROOT / "runs" / f"offline-{c.preset}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MUJOCO_GL", "egl")
    timing_path = out / "stage_seconds.json"
    timing = json.loads(timing_path.read_text()) if timing_path.exists() else {}
    if c.publish and "publish" in c.stages.split(","):
        from experiments.publish import record_suffix

        record_suffix(
            c.allow_dirty
        )  # a dirty tree is refused now, not after hours of stages (and again there)
    for name in c.stages.split(","):
        if name == "publish":
            if c.publish:
                from experiments.publish import publish

                publish(c, out, argv, timing)
            continue
        if name not in STAGES:
            raise SystemExit(f"unknown stage {name!r}; stages are {list(STAGES)} and publish")
        print(f"== {name}", flush=True)
        timed(name, timing, timing_path, lambda: STAGES[name](c, out, out / "recipe.log"))


if __name__ == "__main__":
    main(sys.argv[1:])
