"""kill -9 a tiny training run at chosen or random moments, resume it each time, and check that it ends
with the same weights as an uninterrupted run. tests/test_kill_resume.py runs a short fixed set of kills;
by hand, the longer random version (prints one line per kill and a verdict; exit 1 on a mismatch):

    python tests/kill_resume.py --kills=12 --seed=0          # ~3 min on 2 cores

Moments: "startup" (a random time before the first step), "mid-step" (after the first log line),
"mid-save" (while a save's temp folder exists), "mid-swap" (while ckpt.incoming or ckpt.old exists),
"after-swap" (as soon as a new complete checkpoint is in place), "random" (a random time).
A kill is followed by the same command a user (or quickstart.sh) would run: --resume when the run has
a complete checkpoint, else the original command again.
"""

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def train_cmd(run: Path, dataset: Path, steps: int) -> list:
    return [
        sys.executable,
        "train.py",
        "--backbone",
        "smolvla-tiny",
        f"--dataset={dataset}",
        "--num-experts=4",
        "--top-k=1",
        "--batch-size=2",
        f"--steps={steps}",
        "--save-every=1",
        "--log-every=1",
        "--val-every=0",
        "--lr=1e-3",
        "--warmup-steps=1",
        "--seed=5",
        f"--out-dir={run.parent}",
        f"--run-name={run.name}",
    ]


def has_checkpoint(run: Path) -> bool:
    from fileio import marker

    return any(marker(run / name) for name in ("ckpt", "ckpt.incoming", "ckpt.old"))


def saved_step(run: Path):
    from fileio import marker

    return (marker(run / "ckpt") or {}).get("step")


def launch(run: Path, dataset: Path, steps: int) -> subprocess.Popen:
    cmd = (
        ["python", "train.py", "--resume", str(run)]
        if has_checkpoint(run)
        else train_cmd(run, dataset, steps)
    )
    cmd[0] = sys.executable
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def folder_names(run: Path) -> set:
    return {p.name for p in run.iterdir()} if run.is_dir() else set()


def moment_reached(kind: str, run: Path, t: float, at: float, step0, before: set) -> bool:
    names = folder_names(run) - before  # a killed save's leftovers are not this run's save
    if kind in ("startup", "random"):
        return t >= at
    if kind == "mid-step":
        return (run / "log.jsonl").is_file() and (run / "log.jsonl").stat().st_size > at
    if kind == "mid-save":
        return any(n.startswith(".ckpt.tmp.") for n in names)
    if kind == "mid-swap":
        return "ckpt.incoming" in names or "ckpt.old" in names
    if kind == "after-swap":
        return saved_step(run) not in (None, step0)
    raise ValueError(kind)


def kill_at(kind: str, run: Path, dataset: Path, steps: int, rng: random.Random, horizon: float) -> str:
    """Start (or resume) the run, kill -9 it at the moment `kind`; -> what happened."""
    step0, log0 = saved_step(run), (run / "log.jsonl").stat().st_size if (run / "log.jsonl").is_file() else 0
    at = {"startup": rng.uniform(0, 2.0), "random": rng.uniform(0, horizon), "mid-step": log0}.get(kind, 0)
    before = folder_names(run)
    p, t0 = launch(run, dataset, steps), time.time()
    while p.poll() is None:
        reached = moment_reached(kind, run, time.time() - t0, at, step0, before)
        # the renames of a swap take microseconds: a poll can miss them; then kill two saves on
        missed = not reached and (saved_step(run) or 0) >= (step0 or 0) + 2
        if reached or missed:
            p.send_signal(signal.SIGKILL)
            p.wait()
            return f"killed {time.time() - t0:5.2f} s in, checkpoint step {step0} -> {saved_step(run)}" + (
                " (moment missed: killed 2 saves on)" if missed else ""
            )
        time.sleep(0.001)
    out = p.stdout.read()
    if p.returncode != 0:
        raise AssertionError(f"the run failed before the {kind} kill:\n{out[-3000:]}")
    return f"finished before the {kind} moment came (rc 0)"


def finish(run: Path, dataset: Path, steps: int) -> str:
    p = launch(run, dataset, steps)
    out, _ = p.communicate(timeout=900)
    assert p.returncode == 0, out[-3000:]
    return out


def max_weight_diff(a: Path, b: Path) -> float:
    from safetensors.torch import load_file

    wa, wb = load_file(a / "ckpt" / "model.safetensors"), load_file(b / "ckpt" / "model.safetensors")
    assert wa.keys() == wb.keys()
    return max((wa[k] - wb[k]).abs().max().item() for k in wa)


def make_dataset(root: Path) -> Path:
    from data.writer import write_dataset
    from test_data import make_episodes

    return write_dataset(
        root / "demos", make_episodes(lengths=(14, 10), tasks=("pick up the bowl", "open the drawer"))
    )


def kill_and_resume(root: Path, kinds: list, steps: int, rng: random.Random, log=print) -> dict:
    """An uninterrupted run, then the same run killed at each moment in kinds and resumed; -> the
    comparison."""
    dataset = make_dataset(root)
    t0 = time.time()
    finish(root / "straight", dataset, steps)
    horizon = time.time() - t0
    run = root / "killed"
    for i, kind in enumerate(kinds):
        log(f"kill {i + 1:2d} {kind:10s} {kill_at(kind, run, dataset, steps, rng, horizon)}")
    finish(run, dataset, steps)
    again = subprocess.run(
        [sys.executable, "train.py", "--resume", str(run)], cwd=ROOT, capture_output=True, text=True
    )
    return {
        "kills": len(kinds),
        "steps": steps,
        "max_abs_weight_diff": max_weight_diff(root / "straight", run),
        "final_step": saved_step(run),
        "resume_of_finished_run": (again.returncode, again.stdout[-1000:]),
        "leftover_folders": sorted(p.name for p in run.iterdir() if p.name.startswith((".ckpt", "ckpt."))),
    }


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--kills", type=int, default=12)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    kinds = [
        "startup",
        "mid-step",
        "mid-save",
        "after-swap",
        "mid-swap",
        "mid-save",
    ]  # the last two: in a row
    kinds += [
        rng.choice(["random", "mid-save", "mid-swap", "after-swap", "mid-step"])
        for _ in range(args.kills - len(kinds))
    ]
    res = kill_and_resume(
        Path(tempfile.mkdtemp(prefix="kill_resume.")),
        kinds,
        args.steps,
        rng,
        log=lambda line: print(line, flush=True),
    )
    ok = (
        res["max_abs_weight_diff"] == 0.0
        and res["final_step"] == args.steps
        and not res["leftover_folders"]
        and res["resume_of_finished_run"][0] == 0
    )
    print(json.dumps({**res, "verdict": "same final weights" if ok else "MISMATCH"}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
