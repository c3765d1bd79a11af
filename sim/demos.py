"""Scripted LIBERO demonstrations with a skill label on every frame -> a LeRobot v3.0 dataset.

The LIBERO datasets live on the hub; this records our own, in the real simulator, with the scripted
expert of sim/scripted_expert.py, exactly as the datasets were recorded (sim/libero_env.py holds the
conventions):
two 256x256 cameras rotated 180 degrees, the 8-d state, 7-d delta-EEF actions at 20 Hz, the instruction,
plus a per-frame integer column "skill" whose names are in meta/info.json ("skill_names").

Quick look (one task, 2 demos, one worker; ~2 min here):
    MUJOCO_GL=egl python -m sim.demos --suites=libero_object --tasks=0 --episodes=2 --workers=1 \\
        --out=runs/demos_smoke
The two suites the expert covers fully, 20 demos per task, 2 workers:
    MUJOCO_GL=egl python -m sim.demos --suites=libero_object,libero_spatial --episodes=20 --out=runs/demos
Interrupted? Run the same command again: finished episodes are kept in <out>_staging/ (one .npz each,
failures as .json) and skipped; the dataset is assembled from the staging area at the end. Only assemble:
    python -m sim.demos --suites=libero_object,libero_spatial --episodes=20 --out=runs/demos --assemble-only
The expert's success rate alone (physics only, ~10 s an attempt; nothing rendered or saved):
    MUJOCO_GL=egl python -m sim.demos --suites=libero_goal,libero_10 --episodes=10 --max-attempts=1 \\
        --render=false --out=runs/rates
Read it back:
    from data.lerobot_dataset import LeRobotDataset; ds = LeRobotDataset("runs/demos"); ds[0]["skill"]

Train/test separation: every demonstration starts from a fresh placement (`env.seed(s); env.reset()`),
never from the 50 fixed init states, which stay for evaluation. Seed of attempt a of task t:
10_000 + 1000 t + a (+ 100_000 x the suite's index in SUITES, + --seed).
Kept: an attempt whose env success check passed at some step (as evaluation counts it: an episode ends
there); the plan still runs to its end (release, retract); the report counts the kept ones whose goal
no longer held at the end (successes_not_holding_at_end; e.g. a book that sank below its compartment).
Recording: frame t is the observation before action t. The state is the one env.step returned; the
images are rendered afterwards from the recorded simulator state (see below), which is where the arm is
after the step's last physics sub-step, 2 ms after what a camera rendered inside env.step would show
(mean pixel difference ~0.2-0.9 of 255 at full speed, measured).
Speed: physics ~0.013-0.03 s/step, rendering both cameras 0.12-0.15 s per frame on an idle core
(Mesa EGL; the same at 256, 128 and 64 pixels: the cost is per frame, so a lower --image-size saves no
time). The expert runs with the cameras off; only an episode the env's own success check accepts is
rendered, by restoring each recorded simulator state (`regenerate_obs_from_state`), so failures cost
physics only. Measured per demo on this 2-core machine (2 workers, one llvmpipe thread each, uncompressed
staging, the cores otherwise free; the offline recipe's cpu run): libero_object 39-56 s of a worker
(~125 steps; 2.9 demos/min), libero_10 T0/T7 (two objects, ~235 steps) 62-77 s, T2/T3/T6 (~290 steps)
68-115 s (1.2 demos/min for the five). A py-spy profile of a libero_object worker: rendering the accepted
episode ~45%, env resets (robosuite rebuilds the sim and its EGL context) ~18%, physics ~17%.
Disk: ~11 MB per episode in the dataset (PNG), ~50 MB per staged .npz (uncompressed) (delete <out>_staging
once the dataset is final, if space is short).
Expert success per task (10 fresh placements each, --render=false; docs/expert_success.json): libero_object
10/10 tasks at 100%; libero_spatial 100% but task 4 (bowl in the drawer) 60% and task 6 90%; libero_goal
and libero_10: see sim/scripted_expert.py's docstring.
"""

import contextlib
import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

import cli

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


@dataclass
class DemoConfig:
    suites: tuple = ("libero_object", "libero_spatial")  # LIBERO suites to record, comma list
    tasks: str = "all"  # task ids within each suite: "all", "0,3" or "0-4"
    episodes: int = 20  # successful demonstrations wanted per task
    max_attempts: int = 3  # give up on a task after episodes * max_attempts tries
    out: str = "runs/demos"  # dataset folder; staging area <out>_staging
    workers: int = 2  # simulator processes (spawned: EGL contexts do not survive a fork)
    noise: float = 0.005  # std of the waypoint noise, metres
    seed: int = 0  # added to every episode seed: another value gives another set of placements
    image_size: int = 256  # camera resolution (the LIBERO datasets: 256)
    max_steps: int = 0  # step budget per episode; 0 = the suite's evaluation budget (libero_object: 280)
    assemble_only: bool = False  # skip generation, write the dataset from what is staged
    render: bool = True  # false: run the expert only (no cameras, no dataset) to measure its success rate


def placement_seed(cfg, suite, task_id, attempt):
    """env.seed of a demonstration attempt: a fresh object placement, disjoint from evaluation's fixed init
    states (eval_libero.noise_seed seeds only the policy's noise)."""
    return cfg.seed + 100_000 * SUITES.index(suite) + 10_000 + 1000 * task_id + attempt


def stage_name(suite, task_id, seed):
    return f"{suite}_task{task_id:02d}_seed{seed:07d}"


# ------------------------------------------------------------------------------ one episode
def record_episode(env, seed, max_steps, noise, render=True, observer=None):
    """Run the expert from the placement of `seed`; return (episode dict or None, info dict).

    The episode dict holds per-frame arrays in dataset form: frame t is the observation before action t.
    observer: optional f(env) called after the settle steps, returning g(action, skill) that is called
    after every env.step (sim/skill_detector.py's calibration watches the physics through it).
    """
    from sim import libero_env as le
    from sim.scripted_expert import ScriptedExpert, Unsupported

    t0, c0 = time.time(), time.process_time()  # wall and CPU (all threads, Mesa's included) seconds
    le.set_cameras_enabled(env, False)  # the expert needs no pixels
    le.reset_to_init_state(env, None, seed=seed)  # a fresh placement sampled from the BDDL regions
    raw = le.settle(env)
    expert = ScriptedExpert(env, np.random.default_rng(seed), noise=noise)
    sim_states, states, actions, skills, first_success = [], [], [], [], None
    plan = expert.plan(raw)
    watch = observer(env) if observer is not None else None
    try:
        skill, action = next(plan)
        while len(actions) < max_steps:
            sim_states.append(env.get_sim_state())
            states.append(le.convert_state(raw))
            actions.append(np.clip(action, -1, 1).astype(np.float32))
            skills.append(skill)
            raw, _, done, _ = env.step(actions[-1].astype(np.float64))
            if watch is not None:
                watch(actions[-1], skill)
            first_success = len(actions) if done and first_success is None else first_success
            skill, action = plan.send(raw)
    except StopIteration:  # the plan is finished
        pass
    except Unsupported as e:
        return None, {
            "success": False,
            "reason": str(e),
            "steps": 0,
            "seconds": time.time() - t0,
            "cpu_seconds": 0.0,
        }
    # Success as evaluation counts it: the env's check passed at some step (an episode ends there). The
    # plan still runs to its end (release, retract); final_success says whether the goal still holds.
    final = bool(env.check_success())
    success = final or first_success is not None
    info = {
        "success": success,
        "final_success": final,
        "first_success_step": first_success,
        "steps": len(actions),
        "seconds_physics": time.time() - t0,
        "reason": "" if success else ("step budget" if len(actions) >= max_steps else "env check failed"),
    }
    if not success or not render:
        info.update(seconds=info["seconds_physics"], cpu_seconds=time.process_time() - c0)
        return None, info
    # Render the kept episode: restore each recorded state with the cameras on. The robot state stays
    # the one the env returned while stepping (what a policy sees in closed loop).
    le.set_cameras_enabled(env, True)
    images = {key: [] for key in le.CAMERAS.values()}
    for s in sim_states:
        frame = le.convert_obs(env.regenerate_obs_from_state(s))
        for key in images:
            images[key].append(frame[key])
    le.set_cameras_enabled(env, False)
    episode = {key: np.stack(v) for key, v in images.items()}  # (T, H, W, 3) uint8
    episode.update(
        {
            "observation.state": np.stack(states),
            "action": np.stack(actions),  # (T, 8), (T, 7)
            "skill": np.asarray(skills, dtype=np.int64),
        }
    )  # (T,)
    info.update(seconds=time.time() - t0, cpu_seconds=time.process_time() - c0)
    return episode, info


# ------------------------------------------------------------------------------ workers
_ENV = {}  # per worker process: the env of the last task, reused while jobs stay on that task


def _attempt(job):
    """Worker body: one attempt -> staged .npz (success) or .json (failure); returns the info dict."""
    suite, task_id, seed, staging, cfg = job
    from sim import libero_env as le

    info = {"suite": suite, "task": task_id, "seed": seed}
    try:
        if _ENV.get("key") != (suite, task_id):
            if "env" in _ENV:
                _ENV.pop("env").close()
            _ENV["env"], _ENV["instruction"] = le.make_env(suite, task_id, cfg["image_size"])
            _ENV["key"] = (suite, task_id)
        max_steps = cfg["max_steps"] or le.SUITE_MAX_STEPS[suite]
        episode, result = record_episode(_ENV["env"], seed, max_steps, cfg["noise"], cfg["render"])
        info.update(result, instruction=_ENV["instruction"])
    except Exception:  # a crashed env: drop it (the next job rebuilds it), keep the traceback
        _ENV.clear()
        episode, info = (
            None,
            {**info, "success": False, "reason": traceback.format_exc(limit=4), "seconds": 0},
        )
    path = Path(staging) / stage_name(suite, task_id, seed)
    if episode is not None:
        # uncompressed: zlib took 17% of a worker's time (py-spy, libero_object); assemble() writes the PNGs
        np.savez(str(path) + ".tmp.npz", task=info["instruction"], info=json.dumps(info), **episode)
        os.replace(str(path) + ".tmp.npz", str(path) + ".npz")  # atomic: a killed run leaves no half file
    else:
        path.with_suffix(".json").write_text(json.dumps(info))
    return info


def staged(staging, suite, task_id):
    """{seed: info} of the finished attempts of one task (successes and failures)."""
    out = {}
    for p in Path(staging).glob(f"{suite}_task{task_id:02d}_seed*"):
        if p.name.endswith(".tmp.npz"):
            continue
        seed = int(p.name.split("_seed")[1][:7])
        if p.suffix == ".json":
            out[seed] = json.loads(p.read_text())
        else:
            with np.load(p) as z:
                out[seed] = json.loads(str(z["info"]))
    return out


def generate(cfg, jobs_by_task, staging):
    """Attempt episodes in waves until each task has cfg.episodes successes or runs out of attempts.

    Each wave submits, per task, as many unstaged attempts as successes are still missing. A worker
    that dies (a crashed EGL context) breaks the pool: its attempts were never staged, so the next wave
    retries them in a fresh pool (at most 3 times, then the run stops and says so).
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from sim.workers import worker_threads

    want = cfg.episodes * len(jobs_by_task)
    have = {k: sum(i["success"] for i in staged(staging, *k).values()) for k in jobs_by_task}
    bar = tqdm(
        total=want, initial=sum(min(v, cfg.episodes) for v in have.values()), desc="demos", unit="demo"
    )
    conf = {
        "image_size": cfg.image_size,
        "max_steps": cfg.max_steps,
        "noise": cfg.noise,
        "render": cfg.render,
    }
    pool, crashes = None, 0
    try:
        while True:
            jobs = []
            for (suite, task_id), attempts in jobs_by_task.items():
                done = staged(staging, suite, task_id)
                short = cfg.episodes - have[(suite, task_id)]
                unused = [a for a in attempts if placement_seed(cfg, suite, task_id, a) not in done]
                if (
                    short > 0
                    and unused
                    and not any("no primitive" in i.get("reason", "") for i in done.values())
                ):
                    jobs += [
                        (suite, task_id, placement_seed(cfg, suite, task_id, a), staging, conf)
                        for a in unused[:short]
                    ]
            if not jobs:
                break
            if cfg.workers > 0 and pool is None:
                pool = ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"))
            # workers spawn at submit, each with one llvmpipe/BLAS thread (n workers, n cores: no preemption
            # mid-frame)
            with worker_threads() if pool else contextlib.nullcontext():
                results = (
                    as_completed([pool.submit(_attempt, j) for j in jobs]) if pool else map(_attempt, jobs)
                )
            try:
                for info in results:
                    info = info if isinstance(info, dict) else info.result()
                    key = (info["suite"], info["task"])
                    if info["success"]:
                        have[key] += 1
                        bar.update(1 if have[key] <= cfg.episodes else 0)
                    bar.set_postfix_str(
                        f"{info['suite']}[{info['task']}] {'ok' if info['success'] else 'fail'} "
                        f"{info.get('steps', 0)} steps {info.get('seconds', 0):.0f}s"
                    )
            except BrokenProcessPool:
                crashes, pool = crashes + 1, None
                if crashes > 3:
                    raise SystemExit(
                        "simulator workers crashed 4 times; rerun the same command to resume "
                        "(finished episodes are kept), or try --workers=1"
                    )
                print(f"a worker crashed; restarting the pool ({crashes}/3), its attempts will be retried")
    finally:
        bar.close()
        if pool:
            pool.shutdown()
        elif "env" in _ENV:  # in-process run: close the env before the interpreter tears EGL down
            _ENV.pop("env").close()
            _ENV.clear()


# ------------------------------------------------------------------------------ report + dataset
def report(cfg, keys, staging, wall_run):
    """Per-task success rate of the expert and the generation speed; also written to <out>_report.json."""
    rows = []
    for suite, task_id in keys:
        infos = list(staged(staging, suite, task_id).values())
        ok = [i for i in infos if i["success"]]
        reasons = sorted({i["reason"].splitlines()[-1][:80] for i in infos if not i["success"]})
        rows.append(
            {
                "suite": suite,
                "task": task_id,
                "instruction": next((i["instruction"] for i in infos if "instruction" in i), ""),
                "attempts": len(infos),
                "successes": len(ok),
                "success_rate": len(ok) / max(len(infos), 1),
                "mean_steps": float(np.mean([i["steps"] for i in ok])) if ok else 0.0,
                "successes_not_holding_at_end": sum(not i.get("final_success", True) for i in ok),
                "seconds_per_demo": float(sum(i.get("seconds", 0) for i in infos) / max(len(ok), 1)),
                "failure_reasons": reasons,
            }
        )
    print(
        f"{'suite':<15}{'task':>5}{'ok/tried':>10}{'rate':>7}{'steps':>7}{'s/demo':>8}  "
        "instruction / failures"
    )
    for r in rows:
        print(
            f"{r['suite']:<15}{r['task']:>5}{r['successes']:>5}/{r['attempts']:<4}{r['success_rate']:>7.2f}"
            f"{r['mean_steps']:>7.0f}{r['seconds_per_demo']:>8.0f}  {r['instruction']}"
            + (f"  [{'; '.join(r['failure_reasons'])}]" if r["failure_reasons"] else "")
        )
    total_ok = sum(r["successes"] for r in rows)
    infos = [i for k in keys for i in staged(staging, *k).values()]
    wall, cpu = sum(i.get("seconds", 0) for i in infos), sum(i.get("cpu_seconds", 0) for i in infos)
    # Two rates: per worker as measured (wall clock, shared machine), and from CPU time, what 2 free
    # cores would give (failed attempts included in both: they are part of the cost of a demo).
    summary = {
        "config": dataclasses.asdict(cfg),
        "tasks": rows,
        "wall_seconds_this_run": wall_run,
        "worker_wall_seconds_per_demo": wall / max(total_ok, 1),
        "cpu_seconds_per_demo": cpu / max(total_ok, 1),
        "demos_per_minute_on_2_free_cores": 2 * 60 * total_ok / max(cpu, 1e-9),
    }
    what = "demos" if cfg.render else "successful expert runs (not rendered)"
    print(
        f"{total_ok} {what} from {len(infos)} attempts; per success "
        f"{summary['worker_wall_seconds_per_demo']:.0f} s of a "
        f"worker (wall), {summary['cpu_seconds_per_demo']:.0f} CPU s -> "
        f"{summary['demos_per_minute_on_2_free_cores']:.2f}"
        f"/min on 2 free cores; this run took {wall_run:.0f} s"
    )
    Path(cfg.out + ("_report.json" if cfg.render else "_rates.json")).write_text(
        json.dumps(summary, indent=2)
    )
    return summary


def assemble(cfg, keys, staging, summary, per_task=None):
    """Write the dataset from the staged successes: up to cfg.episodes (or per_task[key]) per task, in task
    order."""
    from data.writer import write_dataset
    from sim.scripted_expert import SKILLS

    files = []
    for suite, task_id in keys:
        ok = sorted(Path(staging).glob(f"{suite}_task{task_id:02d}_seed*.npz"))
        files += [f for f in ok if not f.name.endswith(".tmp.npz")][
            : (per_task or {}).get((suite, task_id), cfg.episodes)
        ]
    if not files:
        raise SystemExit(f"no successful episodes staged in {staging}; nothing to assemble")

    def episodes():
        for f in files:
            with np.load(f) as z:
                yield {"task": str(z["task"]), **{k: z[k] for k in z.files if k not in ("task", "info")}}

    sources = [f.stem for f in files]  # episode i of the dataset came from sources[i]
    write_dataset(
        cfg.out,
        episodes(),
        fps=20,
        robot_type="panda",
        overwrite=True,
        extra_info={
            "skill_names": list(SKILLS),
            "source": "scripted expert (sim/scripted_expert.py, sim/demos.py), fresh placements",
            "episode_sources": sources,
            "expert_success_rate": {f"{r['suite']}/{r['task']}": r["success_rate"] for r in summary["tasks"]},
        },
    )
    print(f"wrote {len(files)} episodes to {cfg.out}")


def main(argv):
    cfg = cli.parse(DemoConfig, argv, doc=__doc__)
    from sim import libero_env as le

    if not cfg.suites:
        raise SystemExit(f"--suites is empty: name at least one of {SUITES}, e.g. --suites=libero_object")
    unknown = [s for s in cfg.suites if s not in SUITES]
    if unknown:
        raise SystemExit(f"unknown suites {unknown}; choose from {SUITES}")
    for key, low in (
        ("episodes", 1),
        ("max_attempts", 1),
        ("workers", 0),
        ("image_size", 16),
        ("max_steps", 0),
    ):
        if getattr(cfg, key) < low:
            raise SystemExit(f"--{key.replace('_', '-')}={getattr(cfg, key)} must be >= {low}")
    if cfg.noise < 0:
        raise SystemExit(f"--noise={cfg.noise} must be >= 0 (metres)")
    keys = [(s, t) for s in cfg.suites for t in cli.parse_ids(cfg.tasks, le.get_suite(s).get_num_tasks())]
    staging = cfg.out.rstrip("/") + ("_staging" if cfg.render else "_rates")  # rates: outcomes only
    os.makedirs(staging, exist_ok=True)
    t0 = time.time()
    if not cfg.assemble_only:
        generate(cfg, {k: range(cfg.episodes * cfg.max_attempts) for k in keys}, staging)
    summary = report(cfg, keys, staging, time.time() - t0)
    if cfg.render:
        assemble(cfg, keys, staging, summary)


if __name__ == "__main__":
    main(sys.argv[1:])
