"""sim/libero_env.py on a real LIBERO env: the dataset conventions (flip, state layout, gripper sign) and the
lazy rendering that skips cameras on unobserved steps. One env for the module (~15 s to build), about
two dozen env steps in all."""

import numpy as np
import pytest

from conftest import require

require("libero.libero", "libero")
from sim import libero_env as le  # noqa: E402

SUITE, TASK = "libero_10", 0


@pytest.fixture(scope="module")
def env():
    env, language = le.make_env(SUITE, TASK, seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def init_states():
    return le.task_info(SUITE, TASK)[2]


def test_observation_matches_dataset_convention(env, init_states):
    raw = le.reset_to_init_state(env, init_states[0], seed=0)
    frame = le.convert_obs(raw)
    for cam, key in le.CAMERAS.items():
        img = frame[key]
        assert img.shape == (256, 256, 3) and img.dtype == np.uint8
        # flipped exactly once: rotated 180 degrees (rows AND columns reversed), no other change
        np.testing.assert_array_equal(img, np.rot90(raw[cam], 2))
        assert not np.array_equal(img, raw[cam])
    # rotated upright: the agentview's top rows are the grey wall, its bottom rows the wooden table;
    # robosuite's raw OpenGL image has them the other way round
    top, bottom = (
        frame[le.CAMERAS["agentview_image"]][:12].astype(float),
        frame[le.CAMERAS["agentview_image"]][-12:].astype(float),
    )
    warmth = lambda x: float((x[..., 0] - x[..., 2]).mean())  # wood is red-brown, the wall grey
    assert warmth(bottom) > warmth(top) + 10, (warmth(top), warmth(bottom))

    # state layout: eef pos (3) | axis-angle of the eef quaternion (xyzw) (3) | gripper qpos (2), float32
    from robosuite.utils.transform_utils import quat2axisangle
    from scipy.spatial.transform import Rotation

    state = frame[le.STATE_KEY]
    assert state.shape == (8,) and state.dtype == np.float32
    np.testing.assert_allclose(state[:3], raw["robot0_eef_pos"], rtol=1e-6)
    np.testing.assert_allclose(
        state[3:6], quat2axisangle(raw["robot0_eef_quat"].copy()), rtol=1e-5, atol=1e-6
    )
    # an independent check of the xyzw order: the axis-angle and the quaternion are the same rotation
    np.testing.assert_allclose(
        Rotation.from_rotvec(state[3:6]).as_matrix(),
        Rotation.from_quat(raw["robot0_eef_quat"]).as_matrix(),
        atol=1e-5,
    )
    # ... read as xyzw it is the orientation of the hand body in the simulator (MuJoCo stores wxyz)
    hand = env.env.robots[0].robot_model.eef_name
    np.testing.assert_allclose(
        Rotation.from_quat(raw["robot0_eef_quat"]).as_matrix(), env.sim.data.get_body_xmat(hand), atol=1e-6
    )
    np.testing.assert_allclose(state[6:], raw["robot0_gripper_qpos"], rtol=1e-6)


def test_quat_to_axis_angle_identity_and_half_turn():
    np.testing.assert_array_equal(le.quat_to_axis_angle([0, 0, 0, 1]), np.zeros(3))
    np.testing.assert_allclose(le.quat_to_axis_angle([0, 0, 1, 0]), [0, 0, np.pi])


def test_settle_opens_the_gripper_and_plus_one_closes_it(env, init_states):
    """The project's settle action (le.settle, and EpisodeRunner's settle steps) opens the fingers: their
    gap grows from closed. Then action[6] = +1 closes them: the dataset's sign (-1 open, +1 close)."""
    le.set_cameras_enabled(env, False)  # physics only, no rendering needed
    le.reset_to_init_state(env, init_states[0], seed=0)
    gap = lambda: float(
        np.abs(np.diff(env.sim.data.qpos[env.env.robots[0]._ref_gripper_joint_pos_indexes]))[0]
    )
    close = np.array([0, 0, 0, 0, 0, 0, 1.0])
    for _ in range(5):
        env.step(close)
    closed = gap()
    le.settle(env, 5)
    opened = gap()
    assert opened > closed + 0.01, (closed, opened)
    for _ in range(5):
        env.step(close)
    assert gap() < opened - 0.01, (opened, gap())
    le.set_cameras_enabled(env, True)


def test_lazy_rendering_is_bit_identical(env, init_states):
    """Cameras switched on only for the observed step give exactly the images of rendering every step,
    and a seeded reset makes the episode independent of the env's history."""
    actions = np.random.default_rng(0).uniform(-1, 1, (5, 7))

    def rollout(lazy):
        le.set_cameras_enabled(env, True)
        le.reset_to_init_state(env, init_states[1], seed=3)
        frames = []
        for i, a in enumerate(actions):
            observe = i in (2, 4)
            if lazy:
                le.set_cameras_enabled(env, observe)
            raw, _, _, _ = env.step(a)
            if observe:
                frames.append(le.convert_obs(raw))
        return frames

    every_step, lazy = rollout(False), rollout(True)
    for a, b in zip(every_step, lazy):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
