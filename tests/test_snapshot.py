"""sim/snapshot.py on a real LIBERO env: after restore, the same actions give bit-identical observations,
images and simulator states, also after a different branch ran in between; and leaving a piece out of the
restore breaks it. One env (~15 s to build), about 150 env steps in all."""

import numpy as np
import pytest

from conftest import require

require("libero.libero", "libero")
from sim import libero_env as le  # noqa: E402
from sim.snapshot import PIECES, restore, snapshot  # noqa: E402

SUITE, TASK = "libero_object", 0


def policy_like(rng, n):
    """Random actions shaped like a policy's: small deltas, the gripper flipping between -1 and +1."""
    a = rng.uniform(-0.5, 0.5, (n, le.ACTION_DIM))  # (n, 7)
    a[:, 6] = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    return a


@pytest.fixture(scope="module")
def env():
    env, _ = le.make_env(SUITE, TASK, seed=0)
    le.set_cameras_enabled(env, False)
    le.reset_to_init_state(env, le.task_info(SUITE, TASK)[2][0], seed=0)
    le.settle(env)
    for a in policy_like(np.random.default_rng(0), 12):  # mid-episode: the gripper's integrator is busy
        env.step(a)
    yield env
    env.close()


def run(env, actions):
    """Step actions, rendering the cameras on the last step only (as EpisodeRunner); -> every step's raw
    observation and flattened sim state, then the env's own bookkeeping."""
    steps = []
    for i, a in enumerate(actions):
        le.set_cameras_enabled(env, i == len(actions) - 1)
        obs, _, _, _ = env.step(a)
        steps.append(({k: np.array(v) for k, v in obs.items()}, np.array(env.get_sim_state())))
    inner = env.env
    books = {"timestep": inner.timestep, "cur_time": inner.cur_time}
    return steps, books


def differences(a, b) -> set:
    """Names of what differs between two run() records: observation keys, "sim_state", bookkeeping keys."""
    (steps_a, books_a), (steps_b, books_b) = a, b
    out = {k for k in books_a if books_a[k] != books_b[k]}
    for (obs_a, state_a), (obs_b, state_b) in zip(steps_a, steps_b, strict=True):
        assert obs_a.keys() == obs_b.keys()
        out |= {k for k in obs_a if not np.array_equal(obs_a[k], obs_b[k])}
        out |= set() if np.array_equal(state_a, state_b) else {"sim_state"}
    return out


def test_restore_repeats_the_continuation_bit_for_bit_after_another_branch(env):
    rng = np.random.default_rng(1)
    fixed = np.tile([0.3, -0.2, -0.4, 0.05, 0.0, 0.1, 1.0], (20, 1))  # down and across, closing
    actions = np.concatenate([fixed, policy_like(rng, 8)])  # (28, 7)
    snap = snapshot(env)
    first = run(env, actions)
    images = [k for k in first[0][-1][0] if k.endswith("_image")]
    assert sorted(images) == sorted(le.CAMERAS), "the last step must be rendered"
    restore(env, snap)
    again = run(env, actions)
    assert differences(first, again) == set()
    # a different branch in between (other actions, other length), then the first actions again
    restore(env, snap)
    other = run(env, policy_like(rng, 17))
    assert not np.array_equal(other[0][-1][1], first[0][16][1]), "the other branch must go elsewhere"
    restore(env, snap)
    third = run(env, actions)
    assert differences(first, third) == set()
    # the restore is itself exact: a snapshot taken right after it equals the saved one, piece by piece
    raw = env.env.sim.data._data
    view = raw.site_xpos  # (nsite, 3), a view into the live MjData
    restore(env, snap)
    assert_same_snapshot(snapshot(env), snap)
    # ... and in place: whoever holds the MjData (the skill detector does) sees the restored state
    assert env.env.sim.data._data is raw
    np.testing.assert_array_equal(view, snap["mjdata"].site_xpos)


def assert_same_snapshot(a, b):
    for field in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "xpos", "sensordata", "time"):
        np.testing.assert_array_equal(getattr(a["mjdata"], field), getattr(b["mjdata"], field), err_msg=field)
    for piece in ("env", "robots", "controllers", "grippers", "observables"):
        for x, y in zip(a[piece], b[piece], strict=True):
            assert x.keys() == y.keys()
            for k in x:
                assert same_value(x[k], y[k]), (piece, k)


def same_value(x, y) -> bool:
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(same_value(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)):
        return len(x) == len(y) and all(same_value(u, v) for u, v in zip(x, y))
    if hasattr(x, "__dict__"):  # robosuite's buffers
        return same_value(vars(x), vars(y))
    return np.array_equal(x, y)


@pytest.mark.parametrize(
    "piece, breaks",
    [
        ("mjdata", {"sim_state", "robot0_eef_pos", "agentview_image"}),  # the physics itself
        ("grippers", {"sim_state", "robot0_gripper_qpos"}),  # the gripper's integrated command
        ("env", {"timestep", "cur_time"}),  # a branch's steps would count toward the 1000-step horizon
    ],
)
def test_leaving_a_piece_out_breaks_the_continuation(env, piece, breaks):
    """Each of these pieces is needed: restored without it, the same actions give another continuation.
    The gripper is held closed before the snapshot and open in the other branch, so its integrated command
    (+-0.01 per physics sub-step, 25 per step, clipped to [-1, 1]) is saturated the other way."""
    rng = np.random.default_rng(2)
    closing, opening = policy_like(rng, 8), policy_like(rng, 8)
    closing[:, 6], opening[:, 6] = 1.0, -1.0
    run(env, closing)
    snap = snapshot(env)
    actions = policy_like(rng, 10)
    actions[:, 6] = 1.0
    first = run(env, actions)
    run(env, opening)  # another branch: moves the arm, opens the gripper, counts steps
    restore(env, snap, leave_out=(piece,))
    diff = differences(first, run(env, actions))
    assert breaks <= diff, (piece, sorted(diff))
    restore(env, snap)  # the full restore: the same actions are exact again
    assert differences(first, run(env, actions)) == set()


def test_unknown_piece_is_refused(env):
    with pytest.raises(ValueError, match="pieces are"):
        restore(env, snapshot(env), leave_out=("qpos",))
    assert "warmstart" in PIECES
