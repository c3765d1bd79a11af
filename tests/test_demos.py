"""sim/demos.py + sim/scripted_expert.py + sim/task_scene.py: one real scripted demonstration of a
libero_object task, read back through data/lerobot_dataset.py with its skill labels, and the resumable
staging. One env build and one ~120-step episode, rendered at 64x64 to keep the test short (~40 s here)."""

import json

import numpy as np
import pytest

from conftest import require

require("libero.libero", "libero")
from sim import demos  # noqa: E402
from sim.scripted_expert import SKILLS  # noqa: E402
from sim.task_scene import hand_cost, wrap_yaw  # noqa: E402


def test_hand_cost_sees_only_what_is_under_the_hand():
    free = np.zeros((0, 2, 3))
    assert hand_cost(np.zeros(2), 0.0, 0.1, free) == 0.0
    tall = np.array([[[-0.01, 0.06, 0.0], [0.01, 0.08, 0.2]]])  # a post 7 cm along +y, 20 cm tall
    low = np.array([[[-0.01, 0.06, 0.0], [0.01, 0.08, 0.05]]])  # the same post below the fingertips
    assert hand_cost(np.zeros(2), 0.0, 0.1, tall) > 0  # fingers along y at yaw 0: the hand covers it
    assert hand_cost(np.zeros(2), np.pi / 2, 0.1, tall) == 0  # turned a quarter: the hand misses it
    assert hand_cost(np.zeros(2), 0.0, 0.1, low) == 0
    assert wrap_yaw(np.pi) == pytest.approx(0.0) and wrap_yaw(0.6 * np.pi) == pytest.approx(-0.4 * np.pi)


def test_one_demo_is_recorded_and_read_back_with_skills(tmp_path):
    from data.lerobot_dataset import LeRobotDataset

    out = tmp_path / "demos"
    argv = [
        "--suites=libero_object",
        "--tasks=0",
        "--episodes=1",
        "--max-attempts=2",
        "--workers=0",
        "--image-size=64",
        f"--out={out}",
    ]
    demos.main(argv)
    ds = LeRobotDataset(out, state_dim=8, action_dim=7)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["skill_names"] == list(SKILLS) and info["fps"] == 20
    assert ds.info["features"]["observation.images.image"]["shape"] == [64, 64, 3]
    assert len(ds.episode_ids) == 1
    skill = ds.columns["skill"]
    T = len(skill)
    assert 60 < T <= 280  # a real pick-and-place, within libero_object's step budget
    # the primitives come in the scripted order, each at least once
    order = [SKILLS[s] for s in skill[np.r_[True, skill[1:] != skill[:-1]]]]
    assert order == ["approach", "grasp", "lift", "transport", "place", "release", "retract"], order
    actions = ds.columns["action"].reshape(T, 7)
    assert np.abs(actions).max() <= 1.0
    grip = actions[:, 6]
    assert (grip[skill == SKILLS.index("lift")] == 1).all() and (
        grip[skill == SKILLS.index("approach")] == -1
    ).all()
    # the state is the robot's: the eef rises during the lift
    state = ds.columns["observation.state"].reshape(T, 8)
    lift = np.flatnonzero(skill == SKILLS.index("lift"))
    assert state[lift[-1], 2] > state[lift[0], 2] + 0.05
    sample = ds[0]
    assert sample["task"] == "pick up the alphabet soup and place it in the basket"
    assert sample["observation.images.image"].shape == (3, 64, 64) and int(sample["skill"]) == 0
    report = json.loads((tmp_path / "demos_report.json").read_text())
    assert report["tasks"][0]["successes"] == 1

    # resumable: the staged episode is kept and the rerun attempts nothing new
    staged = sorted(p.name for p in (tmp_path / "demos_staging").iterdir())
    demos.main(argv)
    assert sorted(p.name for p in (tmp_path / "demos_staging").iterdir()) == staged
    assert len(LeRobotDataset(out).episode_ids) == 1


def test_assemble_takes_each_tasks_own_count_of_staged_episodes(tmp_path):
    """offline.py's sets give each task its own count; a task with more staged (an earlier, larger run)
    contributes only its count, the first ones by seed."""
    staging = tmp_path / "staging"
    staging.mkdir()
    rng = np.random.default_rng(0)
    for suite, task, n in (("libero_object", 0, 3), ("libero_10", 0, 2)):
        for seed in range(n):
            T = 4
            np.savez(
                staging / f"{demos.stage_name(suite, task, seed)}.npz",
                task=f"{suite} {task}",
                info="{}",
                **{
                    "observation.images.image": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8),
                    "observation.images.image2": rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8),
                    "observation.state": rng.normal(size=(T, 8)),
                    "action": rng.normal(size=(T, 7)),
                    "skill": np.zeros(T, dtype=np.int64),
                },
            )
    cfg = demos.DemoConfig(out=str(tmp_path / "demos"), episodes=5)
    keys = [("libero_object", 0), ("libero_10", 0)]
    demos.assemble(cfg, keys, staging, {"tasks": []}, {keys[0]: 2, keys[1]: 1})
    info = json.loads((tmp_path / "demos" / "meta" / "info.json").read_text())
    assert info["episode_sources"] == [
        demos.stage_name("libero_object", 0, 0),
        demos.stage_name("libero_object", 0, 1),
        demos.stage_name("libero_10", 0, 0),
    ]
    assert info["total_episodes"] == 3 and info["total_frames"] == 12
