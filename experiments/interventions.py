"""Closed-loop manual-routing interventions (the paper's Q4: do experts CAUSE their skills?), one resumable
command: at chosen chunks of a free LIBERO rollout, the env is saved exactly and every expert in turn is
forced on the next chunk(s) from the same state with the same flow noise; the detected skills, the motion
and (run to the end) the success of each branch go to <out>/interventions.jsonl.

    # docs/interventions.md's runs: 45 episodes, <= 8 branch points each, 2 chunks forced (~1 h on 2 cores)
    MUJOCO_GL=egl python -m experiments.interventions --policy=RUN/moe/ckpt --out=runs/interventions
    # every branch run on to success or the budget (success measured; 10-20x the CPU)
    MUJOCO_GL=egl python -m experiments.interventions --policy=RUN/moe/ckpt --out=DIR --to-end=true
    # CPU smoke run: one episode, 20 steps, two branch points
    MUJOCO_GL=egl python -m experiments.interventions --policy=RUN/moe/ckpt --out=/tmp/iv \\
        --suites=libero_object:0:1 --max-steps=20 --branch-every=1 --max-branch-points=2
    # on a GPU, in this process: --workers=0 --device=cuda
Interrupted? Run the same command again: finished episodes are skipped (errored ones rerun).

Per episode (eval_libero.py's protocol: fixed init state `trial`, 10 settle steps, noise generator seeded
by eval_libero.noise_seed, --n-action-steps actions per chunk): the policy runs freely. At a branch chunk
c the env (sim/snapshot.py), the skill detector and the noise generator are saved; for each expert
e = 0..E-1 they are restored (checked bit for bit), e is forced on chunks c..c+forced_chunks-1 with the
noise the free rollout draws there, then the router decides again (to the end, or --to-end=false: stop).
Then the free rollout is restored and goes on. Branch chunks: 0, k, 2k, ... (k = --branch-every) while the
free rollout runs, at most --max-branch-points per episode. Every expert is forced at every branch point,
so each is forced where the router would not pick it; the router's own pick (top-1) repeats the free
rollout bit for bit (recorded per branch point as "exact").

Results: line 1 the header {"kind": "interventions", "protocol": {...}}, then one line per episode
(docs/interventions.md, "Branching interventions", has the schema). A rerun appends a new line for an
episode that errored: read the LAST line of each episode key.
"""

import dataclasses
import json
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import cli
from eval_libero import (
    SIM_AND_MODEL_PACKAGES,
    check_fits_libero,
    free_policy_key,
    noise_seed,
    package_versions,
    to_batch,
    weights_sha1,
)
from experiments.publish import git_commit
from experiments.recipe import parse_sets
from router import chunk_expert
from sim import libero_env as le
from sim import snapshot as sim_snapshot
from sim.skill_detector import Rules, SkillDetector
from sim.video import write_gif

RESULTS = "interventions.jsonl"


@dataclass
class InterventionsConfig:
    policy: str = ""  # a MoE checkpoint folder or hub id (a preset name: random init, smoke tests only)
    out: str = ""  # results folder: interventions.jsonl, films/
    suites: str = "libero_object:all:2;libero_10:0,2,3,6,7:5"  # suite:tasks:trials sets, ';' between
    branch_every: int = 2  # branch at chunks 0, k, 2k, ... of the free rollout
    max_branch_points: int = 8  # at most this many branch points per episode
    forced_chunks: int = 2  # chunks forced per branch: 1 (c) or 2 (c and c+1: time to close on an object)
    to_end: bool = False  # true: branches go on to success or the budget (10-20x the CPU); false: stop
    n_action_steps: int = 10  # actions executed per chunk (eval_libero's protocol)
    num_steps: int = 0  # flow-matching Euler steps per chunk; 0 = the policy's
    seed: int = 7  # env seed seed+trial, noise seed eval_libero.noise_seed(seed, task, trial)
    max_steps: int = 0  # policy steps per episode and branch; 0 = the suite's budget (tests lower it)
    workers: int = 2  # episode processes (CPU, one thread each); 0 = in this process (--device applies)
    film: int = 3  # GIFs of the first N branch points of each suite's first episode (free + each expert)
    device: str = "auto"  # --workers=0 only: auto = cuda > mps > cpu; the worker processes use the CPU
    dtype: str = "auto"  # auto (bf16 autocast on CUDA, fp32 elsewhere) | fp32 | bf16
    num_experts: int = 4  # presets only: E; a checkpoint brings its own


# ------------------------------------------------------------------------------ options and protocol
def episode_jobs(cfg: InterventionsConfig) -> list:
    """--suites -> [{"episode": "suite/task/trial", "suite", "task_id", "trial"}] in suite, task, trial
    order."""
    jobs = []
    for suite, tasks, trials in parse_sets(cfg.suites):
        if suite not in le.SUITE_MAX_STEPS:
            raise SystemExit(f"--suites: unknown suite {suite!r}; choose from {sorted(le.SUITE_MAX_STEPS)}")
        if not 1 <= trials <= 50:
            raise SystemExit(
                f"--suites: {suite} asks for {trials} trials; each task has 50 init states (1..50)"
            )
        for task_id in cli.parse_ids(tasks, le.get_suite(suite).get_num_tasks()):
            for trial in range(trials):
                jobs.append(
                    {
                        "episode": f"{suite}/{task_id}/{trial}",
                        "suite": suite,
                        "task_id": task_id,
                        "trial": trial,
                    }
                )
    if not jobs:
        raise SystemExit(f"--suites={cfg.suites!r} names no episode: sets look like libero_object:all:2")
    return jobs


def check_options(cfg: InterventionsConfig):
    if not cfg.policy:
        raise SystemExit("--policy is required: a MoE checkpoint folder (e.g. runs/moe/ckpt)")
    if not cfg.out:
        raise SystemExit("--out is required: the results folder (interventions.jsonl, films/)")
    if cfg.forced_chunks not in (1, 2):
        raise SystemExit(f"--forced-chunks={cfg.forced_chunks}: 1 (chunk c) or 2 (chunks c and c+1)")
    for key in ("branch_every", "max_branch_points", "n_action_steps"):
        if getattr(cfg, key) < 1:
            raise SystemExit(f"--{key.replace('_', '-')}={getattr(cfg, key)} must be >= 1")
    for key in ("workers", "film", "max_steps", "num_steps", "seed"):
        if getattr(cfg, key) < 0:
            raise SystemExit(f"--{key.replace('_', '-')}={getattr(cfg, key)} must be >= 0")
    cli.autocast("cpu", cfg.dtype)  # refuses an unknown --dtype now


def branch_rule(cfg) -> str:
    return (
        f"chunks 0, {cfg.branch_every}, {2 * cfg.branch_every}, ... of the free rollout (every "
        f"{cfg.branch_every}-th chunk from the first) while it runs, at most {cfg.max_branch_points} per "
        f"episode; every expert forced at every branch point"
    )


def protocol(cfg, policy, jobs) -> dict:
    sets, policy_cfg = parse_sets(cfg.suites), policy.config
    return {
        "policy": cfg.policy,
        "weights_sha1": weights_sha1(policy),  # what a resume must match: the weights, not their path
        "backbone": policy_cfg.backbone,
        "num_experts": policy_cfg.num_experts,
        "top_k": policy_cfg.top_k,
        "router_input": policy_cfg.router_input,
        "router_sees_action": policy_cfg.router_sees_action,
        "suites": [s for s, _, _ in sets],
        "tasks": {s: sorted({j["task_id"] for j in jobs if j["suite"] == s}) for s, _, _ in sets},
        "trials": {s: n for s, _, n in sets},
        "branch_chunks": branch_rule(cfg),
        "branch_every": cfg.branch_every,
        "max_branch_points": cfg.max_branch_points,
        "n_action_steps": cfg.n_action_steps,
        "num_steps": cfg.num_steps or policy_cfg.num_steps,
        "forced_chunks": cfg.forced_chunks,
        "to_end": cfg.to_end,
        "seed": cfg.seed,
        "max_steps": {s: cfg.max_steps or le.SUITE_MAX_STEPS[s] for s, _, _ in sets},
        "settle_steps": le.NUM_SETTLE_STEPS,
        "image_size": le.IMAGE_SIZE,
        "dtype": cfg.dtype,
        "detector_rules": dataclasses.asdict(Rules()),  # sim/skill_detector's thresholds (calibrated)
        "versions": package_versions(),
        "commit": git_commit(),  # of the run's first invocation: a resume under another commit is allowed
        "command": " ".join(["python -m experiments.interventions", *sys.argv[1:]]),
    }


def protocol_changes(old: dict, new: dict) -> dict:
    """{field: (old, new)} of what differs; the command may (workers, film), the platform line may too, and
    the policy's path where the weights' sha1 is recorded (eval_libero.free_policy_key)."""
    out, free = {}, {"command", "commit", free_policy_key(old)}
    for k in sorted((set(old) | set(new)) - free):
        a, b = old.get(k), new.get(k)
        if k == "versions":
            a, b = ({p: (v or {}).get(p) for p in SIM_AND_MODEL_PACKAGES} for v in (a, b))
        if a != b:
            out[k] = (a, b)
    return out


def load_policy(cfg, device: str):
    """--policy -> the MoE policy (fast drop-ins on), refused when dense or not LIBERO-shaped."""
    import fast
    from policy import VLAPolicy

    try:
        policy = fast.enable(VLAPolicy.load(cfg.policy, device, cfg.num_experts, 1))
    except (FileNotFoundError, RuntimeError, ValueError, KeyError, NotImplementedError) as e:
        raise SystemExit(f"--policy={cfg.policy}: {e}") from None
    if policy.config.num_experts == 0:
        raise SystemExit(
            f"--policy={cfg.policy} is dense (num_experts=0): it has no experts to force; "
            "pass a MoE checkpoint (train.py --num-experts=E with E > 0)"
        )
    check_fits_libero(policy.config, cfg.policy)
    if not 1 <= cfg.n_action_steps <= policy.config.chunk_size:
        raise SystemExit(f"--n-action-steps={cfg.n_action_steps} must be in 1..{policy.config.chunk_size}")
    return policy


# ------------------------------------------------------------------------------ one episode
def film_image(frame) -> np.ndarray:
    """A dataset-format frame -> the film's picture: the images as the policy sees them, agentview | wrist."""
    return np.concatenate([frame[k] for k in le.CAMERAS.values()], axis=1)  # (H, 2W, 3)


class Brancher:
    """Runs episodes with their branches inside one process: one policy, one env at a time (per task)."""

    def __init__(self, cfg: InterventionsConfig, policy, device: str):
        self.cfg, self.policy, self.device = cfg, policy, device
        self.amp = cli.autocast(device, cfg.dtype)
        self.runners = {}  # suite -> le.EpisodeRunner (env lifecycle, reset + settle)
        le.quiet_robosuite()
        from sim.scripted_expert import SKILLS  # imports robosuite

        self.skills = SKILLS  # the detector's skill ids -> names
        pc = policy.config
        # Forcing the router's pick repeats the free chunk only where the free chunk uses that one expert
        # with weight 1: top-1 routing, decided once per chunk.
        self.comparable = pc.top_k == 1 and not pc.router_sees_action

    def runner(self, suite):
        for other in [s for s in self.runners if s != suite]:
            self.runners.pop(other).close()  # one env alive per process
        if suite not in self.runners:
            self.runners[suite] = le.EpisodeRunner(suite, seed=self.cfg.seed, max_steps=self.cfg.max_steps)
        return self.runners[suite]

    def close(self):
        for r in self.runners.values():
            r.close()

    def plan(self, frame, language, gen, force: int):
        """One chunk: (actions (n_action_steps, 7), chunk expert, router probs); the noise (1, H, D) comes
        from the episode's generator, as in eval_libero.run_episodes; force = expert id or -1 (router)."""
        pc = self.policy.config
        noise = torch.randn(pc.chunk_size, pc.max_action_dim, generator=gen)[None].to(self.device)
        batch = to_batch([frame], [language], self.device)
        forced = None if force < 0 else torch.tensor([force], device=self.device)
        with torch.no_grad(), self.amp:
            actions, routing = self.policy.sample_actions(
                batch, noise=noise, num_steps=self.cfg.num_steps or None, force_expert=forced
            )
        actions = actions[0, : self.cfg.n_action_steps].float().cpu().numpy()  # (n_action_steps, 7)
        probs = [round(float(p), 4) for p in routing.probs[0]]
        return actions, int(chunk_expert(routing)[0]), probs

    def step_chunk(self, env, det, actions, steps, max_steps, films=(), label=(None, "")):
        """Execute actions until done or the budget; the detector sees every step. Cameras render on the
        last step only (images bit-identical to every-step rendering), every step while filming.
        -> (raw obs of the last step, done = LIBERO's success, steps so far)."""
        raw, done = None, False
        n = min(len(actions), max_steps - steps)
        for i in range(n):
            le.set_cameras_enabled(env, bool(films) or i == n - 1)
            raw, _, done, _ = env.step(np.asarray(actions[i], dtype=np.float64))
            det.observe(env, actions[i])
            steps += 1
            for frames in films:
                frames.append((film_image(le.convert_obs(raw)), label))
            if done:
                break
        return raw, bool(done), steps

    def save(self, env, det, gen, frame):
        return {
            "env": sim_snapshot.snapshot(env),
            "det": det.snapshot(),
            "gen": gen.get_state(),
            "state": np.array(env.get_sim_state()),
            "frame": frame,
        }

    def restore(self, env, det, gen, saved):
        """Back to the branch point; checked: the sim state and the observation the policy planned from."""
        sim_snapshot.restore(env, saved["env"])
        det.restore(saved["det"])
        gen.set_state(saved["gen"])
        obs = le.convert_obs(env.env._get_observations())
        if not np.array_equal(env.get_sim_state(), saved["state"]) or any(
            not np.array_equal(obs[k], v) for k, v in saved["frame"].items()
        ):
            raise RuntimeError(
                "sim/snapshot.py restored another state than the one saved at the branch point"
            )

    def run_episode(self, job, film: int = 0, trace=None) -> dict:
        """One episode with its branch points -> its results line. film: GIFs of the first `film` branch
        points. trace (tests): a list that gets (kind, chunk, expert, actions, sim state after the chunk),
        kind "free" or ("branch", c, e)."""
        cfg = self.cfg
        runner = self.runner(job["suite"])
        frame = runner.start(job["task_id"], job["trial"])["frame"]  # reset to init state `trial` + settle
        env, language, max_steps = runner.env, runner.language, runner.max_steps
        det = SkillDetector(env)
        gen = torch.Generator().manual_seed(noise_seed(cfg.seed, job["task_id"], job["trial"]))
        t0, steps, done, chunks, points, free_films = time.time(), 0, False, [], [], []
        while not done and steps < max_steps:
            c, t = len(chunks), steps
            branch_here = c % cfg.branch_every == 0 and len(points) < cfg.max_branch_points
            saved = self.save(env, det, gen, frame) if branch_here else None
            actions, expert, probs = self.plan(frame, language, gen, -1)
            gen_after = gen.get_state()
            if branch_here:
                filmed = len(points) < film
                point = self.branch_point(
                    env, det, gen, saved, job, c, t, expert, probs, language, max_steps, filmed, trace
                )
                points.append(point)
                self.restore(env, det, gen, saved)  # the free rollout goes on from the branch point
                gen.set_state(gen_after)  # ... past this chunk's noise, drawn above
                if filmed:
                    free_films.append(
                        (
                            [(film_image(frame), (expert, f"chunk {c} branch point"))],
                            self.film_path(job, c, "free"),
                            c + cfg.forced_chunks,
                        )
                    )
            films = [f for f, _, until in free_films if cfg.to_end or c < until]
            raw, done, steps = self.step_chunk(
                env, det, actions, steps, max_steps, films, (expert, f"chunk {c} E{expert}")
            )
            chunks.append(
                {
                    "chunk": c,
                    "t": t,
                    "expert": expert,
                    "probs": probs,
                    "skill": self.skills[det.chunk_skill(t, steps)],
                }
            )
            if trace is not None:
                trace.append(("free", c, expert, actions, np.array(env.get_sim_state())))
            if branch_here:  # did forcing the router's own pick repeat this free chunk bit for bit?
                repeat = point.pop("_router_branch")
                here = (actions.tobytes(), env.get_sim_state().tobytes())
                point["exact"] = repeat == here if self.comparable else None
            frame = None if done or steps >= max_steps else le.convert_obs(raw)
        success = bool(done and env.check_success())  # LIBERO's done is its success check
        for frames, path, _ in free_films:
            write_gif(frames, path)
        return {
            **job,
            "task": language,
            "free": {"success": success, "steps": steps, "chunks": chunks},
            "branch_points": points,
            "wall_s": round(time.time() - t0, 2),
            "error": None,
        }

    def film_path(self, job, c, what):
        return str(
            Path(self.cfg.out) / "films" / f"{job['suite']}_t{job['task_id']:02d}_trial{job['trial']:02d}"
            f"_c{c:02d}_{what}.gif"
        )

    def branch_point(
        self, env, det, gen, saved, job, c, t, router_expert, probs, language, max_steps, filmed, trace
    ):
        """Every expert forced on chunks c..c+forced_chunks-1 from the saved state, then (--to-end) the
        router to the end. -> the branch point's record (its "_router_branch": the router's pick's first
        forced chunk, compared with the free chunk once that has run)."""
        cfg = self.cfg
        point = {
            "chunk": c,
            "t": t,
            "router_expert": router_expert,
            "probs": probs,
            "missed_grasp_before": bool(det.missed_grasp(0, t)),
            "holding": bool(det.holding()),
            "branches": [],
        }
        for e in range(self.policy.config.num_experts):
            self.restore(env, det, gen, saved)
            t0, frame, steps, done, spans = time.time(), saved["frame"], t, False, []
            films = [[(film_image(frame), (e, f"chunk {c} branch point"))]] if filmed else []
            for k in range(cfg.forced_chunks):
                if done or steps >= max_steps:
                    break  # the episode ended inside the forced chunks
                actions, _, _ = self.plan(frame, language, gen, e)
                start = steps
                raw, done, steps = self.step_chunk(
                    env, det, actions, steps, max_steps, films, (e, f"chunk {c + k} E{e} forced")
                )
                spans.append((start, steps))
                if k == 0 and e == router_expert:
                    point["_router_branch"] = (actions.tobytes(), env.get_sim_state().tobytes())
                if trace is not None:
                    trace.append((("branch", c, e), c + k, e, actions, np.array(env.get_sim_state())))
                frame = None if done or steps >= max_steps else le.convert_obs(raw)
            forced_end, holding_after = steps, bool(det.holding())
            cc = c + len(spans)
            while cfg.to_end and not done and steps < max_steps:  # the router decides again
                actions, expert, _ = self.plan(frame, language, gen, -1)
                raw, done, steps = self.step_chunk(
                    env, det, actions, steps, max_steps, films, (expert, f"chunk {cc} E{expert}")
                )
                if trace is not None:
                    trace.append((("branch", c, e), cc, expert, actions, np.array(env.get_sim_state())))
                frame, cc = (None if done or steps >= max_steps else le.convert_obs(raw)), cc + 1
            success = bool(done and env.check_success()) if (done or cfg.to_end) else None
            point["branches"].append(
                {
                    "expert": e,
                    "skills": [self.skills[det.chunk_skill(a, b)] for a, b in spans],
                    "step_skills": [int(x) for x in det.labels()[t:forced_end]],
                    "motion": det.motion(t, forced_end),
                    "holding_after": holding_after,
                    "success": success,
                    "steps": steps,
                    "wall_s": round(time.time() - t0, 2),
                }
            )
            if filmed:
                write_gif(films[0], self.film_path(job, c, f"E{e}"))
        return point


# ------------------------------------------------------------------------------ processes and the file
_WORKER = {}  # this worker process's Brancher


def init_worker(cfg_dict: dict):
    """A pool process: one CPU thread (the envs and policies of all workers share the cores), the policy
    loaded once."""
    torch.set_num_threads(1)
    cfg = InterventionsConfig(**cfg_dict)
    _WORKER["brancher"] = Brancher(cfg, load_policy(cfg, "cpu"), "cpu")


def run_job(job: dict, film: int = 0, brancher=None, trace=None) -> dict:
    """One episode's results line; an exception becomes its "error" (the episode reruns on resume)."""
    brancher = brancher or _WORKER["brancher"]
    try:
        return brancher.run_episode(job, film, trace)
    except Exception:
        brancher.close()  # a broken env is rebuilt for the next episode
        return {**job, "free": None, "branch_points": [], "error": traceback.format_exc(limit=8)}


def read_existing(path: Path):
    """(header, {episode key: line}) of a results file; a last line cut by a kill is dropped from the file."""
    text = path.read_text()
    lines = text.split("\n")
    good, records = [], []
    for i, line in enumerate(lines):
        if not line:
            continue
        try:
            records.append(json.loads(line))
            good.append(line)
        except ValueError:
            if i < len(lines) - 1 and any(lines[i + 1 :]):
                raise SystemExit(
                    f"{path} line {i + 1} is not JSON (and not the last line): the file is corrupt; "
                    "move it away and rerun"
                ) from None
            print(f"{path}: dropping its unfinished last line (a run was killed while writing it)")
            path.write_text("".join(x + "\n" for x in good))
    if not records or records[0].get("kind") != "interventions":
        raise SystemExit(f"{path} has no interventions header: choose another --out")
    return records[0], {r["episode"]: r for r in records[1:]}


def jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def run(cfg: InterventionsConfig, trace=None) -> Path:
    """The whole command; returns the results path. trace (tests, --workers=0): see Brancher.run_episode."""
    from fileio import lock_folder

    check_options(cfg)
    jobs = episode_jobs(cfg)
    device = cli.pick_device(cfg.device) if cfg.workers == 0 else "cpu"
    policy = load_policy(cfg, device)
    out = Path(cfg.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SystemExit(f"--out={cfg.out}: cannot create it ({e.strerror or e}); choose a writable folder")
    _lock = lock_folder(out, "interventions folder", "--out")  # noqa: F841 (held until this process ends)
    path, proto = out / RESULTS, protocol(cfg, policy, jobs)
    finished = {}
    if path.exists():
        header, finished = read_existing(path)
        changed = protocol_changes(header["protocol"], proto)
        if changed:
            raise SystemExit(
                f"{path} was written with another protocol: "
                + "; ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in changed.items())
                + ". Rerun with the same options or choose another --out"
            )
        finished = {k for k, r in finished.items() if r.get("error") is None}
        print(f"resume: {len(finished)} finished episodes kept (errored ones run again)")
    else:
        with open(path, "w") as f:
            f.write(json.dumps({"kind": "interventions", "protocol": proto}) + "\n")
    todo = [j for j in jobs if j["episode"] not in finished]
    first_of_suite = {}
    for j in jobs:
        first_of_suite.setdefault(j["suite"], j["episode"])
    films = {j["episode"]: cfg.film if first_of_suite[j["suite"]] == j["episode"] else 0 for j in jobs}
    print(
        f"policy {cfg.policy}: E={policy.config.num_experts}, {len(todo)} of {len(jobs)} episodes to run, "
        f"branch rule: {branch_rule(cfg)} -> {path}"
    )

    times = {"episode": [], "branch": []}

    def write(rec):  # one flushed line per finished episode: an interrupted run keeps what it did
        with open(path, "a") as f:
            f.write(json.dumps(rec, default=jsonable) + "\n")
            f.flush()
        if rec["error"] is None:
            times["episode"].append(rec["wall_s"])
            times["branch"] += [b["wall_s"] for p in rec["branch_points"] for b in p["branches"]]
        else:
            tqdm.write(f"episode {rec['episode']} failed (it reruns on resume):\n{rec['error']}")

    bar = tqdm(total=len(todo), desc="interventions", unit="ep")
    if cfg.workers == 0:
        brancher = Brancher(cfg, policy, device)
        try:
            for job in todo:
                write(run_job(job, films[job["episode"]], brancher, trace))
                bar.update(1)
        finally:
            brancher.close()
    else:
        del policy  # each worker loads its own copy
        import multiprocessing as mp

        from sim.workers import worker_threads

        try:
            with (
                worker_threads(),
                ProcessPoolExecutor(
                    cfg.workers,
                    mp_context=mp.get_context("spawn"),
                    initializer=init_worker,
                    initargs=(dataclasses.asdict(cfg),),
                ) as pool,
            ):
                futures = [pool.submit(run_job, j, films[j["episode"]]) for j in todo]
                for fut in as_completed(futures):
                    write(fut.result())
                    bar.update(1)
        except BrokenProcessPool:
            raise SystemExit(
                "a worker process died (a MuJoCo or EGL crash, or out of memory): the finished "
                f"episodes are in {path}; rerun the same command to resume"
            ) from None
    bar.close()
    if times["episode"]:
        print(
            f"wall seconds: {np.mean(times['episode']):.1f} per episode ({len(times['episode'])} episodes), "
            f"{np.mean(times['branch']):.2f} per branch ({len(times['branch'])} branches), "
            f"{cfg.workers or 1} process(es)"
        )
    return path


def main(argv):
    cfg = cli.parse(InterventionsConfig, argv, doc=__doc__)
    run(cfg)


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except KeyboardInterrupt:
        print(
            "\ninterrupted: every finished episode is in the results file; rerun the same command",
            file=sys.stderr,
        )
        sys.exit(130)
