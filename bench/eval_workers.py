"""LIBERO evaluation throughput: env steps/s of eval_libero.py's loop (policy calls included) with n worker
processes, per n; bench/speed.py runs it for its eval-worker ratio.

    python -m bench.eval_workers --policy=smolvla-tiny --suite=libero_10 --workers=1,2,1,2   # repeats allowed
"""

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass

import cli
from eval_libero import EvalConfig, check_options, load_policy, package_versions, run_episodes
from sim import libero_env as le


@dataclass
class WorkersConfig:
    policy: str = (
        "smolvla-tiny"  # as eval_libero.py --policy (a preset: random weights, never succeeds early)
    )
    suite: str = "libero_10"  # the suite whose task 0 is stepped
    workers: str = "1,2"  # worker counts to time, in this order, e.g. 1,2,2,1
    steps: int = 60  # policy steps per episode (two episodes per worker, the second timed)
    n_action_steps: int = 10  # actions executed per chunk
    device: str = "auto"  # auto = cuda > mps > cpu
    dtype: str = "auto"  # auto | fp32 | bf16, as eval_libero.py


def bench_workers(cfg: EvalConfig, counts: list[int], policy_steps: int) -> list[dict]:
    """Env steps/s (all workers together) of the full loop, policy calls included, per worker count.

    Per count n: 2n episodes of task 0, `policy_steps` policy steps each (a random policy never succeeds
    early). Each worker's first episode builds its env (~15 s, not what we measure); the window runs
    from the first start to the last end of the other n episodes. Env steps = settle + policy steps.
    The policy waits for every worker at each round (batch_wait 600 s), so the n timed episodes run side
    by side: on a busy machine one env build can take twice another's, and the timed episodes would
    otherwise run one after the other and measure 1x.
    """
    check_options(cfg)
    device = cli.pick_device(cfg.device)
    policy = load_policy(cfg, device)
    task = le.get_suite(cfg.suite).get_task(0).language
    rows = []
    for n in counts:
        jobs = [{"task_id": 0, "trial": i, "variant": "free", "task": task} for i in range(2 * max(n, 1))]
        ends = []
        lockstep = dataclasses.replace(cfg, force_expert=-1, batch_wait=600.0)
        stats = run_episodes(
            lockstep,
            policy,
            jobs,
            n,
            policy_steps,
            lambda rec: ends.append((time.time(), rec)),
            device,
            progress=False,
        )
        if any(rec["error"] for _, rec in ends):
            raise SystemExit(f"bench: an episode failed: {[rec['error'] for _, rec in ends if rec['error']]}")
        measured = [(end, rec) for end, rec in ends if rec["trial"] >= max(n, 1)]
        seconds = max(end for end, _ in measured) - min(end - rec["wall_s"] for end, rec in measured)
        env_steps = sum(rec["steps"] + le.NUM_SETTLE_STEPS for _, rec in measured)
        t0 = min(end - rec["wall_s"] for end, rec in ends)
        rows.append(
            {
                "workers": n,
                "env_steps": env_steps,
                "seconds": round(seconds, 2),
                "timed_episodes_s": [
                    (round(end - rec["wall_s"] - t0, 1), round(end - t0, 1)) for end, rec in measured
                ],
                "env_steps_per_s": round(env_steps / seconds, 2),
                "policy_calls": stats["policy_calls"],
                "policy_s_per_call": round(stats["policy_s"] / max(stats["policy_calls"], 1), 3),
            }
        )
        rate = env_steps / seconds
        print(f"workers {n}: {env_steps} env steps in {seconds:.1f} s = {rate:.2f} env steps/s")
    for r in rows:
        r["speedup"] = round(r["env_steps_per_s"] / rows[0]["env_steps_per_s"], 2)
    print(
        json.dumps(
            {
                "bench": rows,
                "versions": package_versions(),
                "n_action_steps": cfg.n_action_steps,
                "cpu_count": os.cpu_count(),
                "loadavg_1min": os.getloadavg()[0],
            }
        )
    )
    return rows


def main(argv):
    cfg = cli.parse(WorkersConfig, argv, doc=__doc__)
    try:
        counts = [int(n) for n in cfg.workers.split(",")]
    except ValueError:
        raise SystemExit(f"--workers={cfg.workers}: worker counts like 1,2") from None
    if cfg.steps < 1 or any(n < 0 for n in counts):
        raise SystemExit(f"--steps={cfg.steps} must be >= 1 and --workers={cfg.workers} counts >= 0")
    eval_cfg = EvalConfig(
        policy=cfg.policy,
        suite=cfg.suite,
        n_action_steps=cfg.n_action_steps,
        device=cfg.device,
        dtype=cfg.dtype,
    )
    bench_workers(eval_cfg, counts, cfg.steps)


if __name__ == "__main__":
    main(sys.argv[1:])
