"""LIBERO environments with the observation and action conventions of the LIBERO datasets.

A policy trained on `HuggingFaceVLA/libero` (or `lerobot/libero`) must see in closed loop exactly what it
saw in training. Every convention lives here, once:

    env obs (robosuite, OpenGL image convention: rows bottom-up)
      agentview_image           (256, 256, 3) uint8 --rot180--> "observation.images.image"
      robot0_eye_in_hand_image  (256, 256, 3) uint8 --rot180--> "observation.images.image2"
      robot0_eef_pos (3) + axis_angle(robot0_eef_quat xyzw) (3) + robot0_gripper_qpos (2)
                                                    --------> "observation.state" (8,) float32
    action (7,) = delta eef position (3) + delta axis-angle (3) in [-1, 1] + gripper (-1 open, +1 close)

Episode protocol (LIBERO / openpi / lerobot): build the env once per task; per episode `env.seed(seed +
trial)`, `env.reset()` THEN `env.set_init_state(init_states[trial])` (the reverse order wipes the fixed
start; the per-episode seed makes an episode independent of which worker ran what before it), then
10 settle steps of [0,0,0,0,0,0,-1] while objects fall into place, then at most SUITE_MAX_STEPS policy
steps; success is the env's own check. Rendering is the slow part here (0.06-0.07 s per camera per step
with Mesa's software EGL on an idle core, physics 0.013-0.05 s), so `EpisodeRunner` renders the cameras only
on the steps whose observation is read (the last step of each executed chunk); the images are bit-identical to
rendering every step (tests/test_libero_env.py checks it), the physics never depends on rendering.

`make_env`, `reset_to_init_state`, `settle` and `convert_obs` are the small stable API that the
demonstration generator (sim/demos.py) reuses; `EpisodeRunner` runs eval_libero.py's episodes, one per
worker process (sim/workers.py: a crash costs one episode); filmed episodes are written by sim/video.py.
Import needs `MUJOCO_GL=egl` on a headless Linux machine (set below if unset).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must be set before mujoco is imported

import contextlib
import functools
import io
import logging
import math

import numpy as np

from sim.video import write_gif

# Suites and their step budgets (policy steps, settle steps not counted). lerobot's values; openpi uses
# 220 for libero_spatial. Each suite has 10 tasks (libero_90: 90) with 50 fixed init states per task.
SUITE_MAX_STEPS = {
    "libero_spatial": 280,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
CAMERAS = {
    "agentview_image": "observation.images.image",
    "robot0_eye_in_hand_image": "observation.images.image2",
}
STATE_KEY = "observation.state"
STATE_DIM, ACTION_DIM = 8, 7
IMAGE_SIZE = 256  # the datasets were rendered at 256x256; 128 or 360 changes what the policy sees
NUM_SETTLE_STEPS = 10
SETTLE_ACTION = np.array([0, 0, 0, 0, 0, 0, -1.0])  # hold still, gripper open (-1 = open, +1 = close)


def quiet_robosuite():
    """robosuite warns at import (3 lines) that it has no private macro file; we need none (make_env refuses
    one that flips the images), and every worker process would print it again."""
    logging.getLogger("robosuite_logs").setLevel(
        logging.ERROR
    )  # its handlers filter by level; the logger first


@functools.lru_cache(maxsize=None)
def get_suite(suite_name):
    """The LIBERO benchmark object (task list in the standard order 0)."""
    quiet_robosuite()
    from libero.libero import benchmark

    if suite_name not in SUITE_MAX_STEPS:
        raise ValueError(f"unknown suite {suite_name!r}; choose one of {sorted(SUITE_MAX_STEPS)}")
    with contextlib.redirect_stdout(io.StringIO()):  # "[info] Applying task order index 0 ...", per process
        return benchmark.get_benchmark(suite_name)(task_order_index=0)


def task_info(suite_name, task_id):
    """(task name, language instruction, fixed init states (50, state_size) float64) of one task."""
    suite = get_suite(suite_name)
    task = suite.get_task(task_id)
    return task.name, task.language, suite.get_task_init_states(task_id)


def make_env(suite_name, task_id, image_size=IMAGE_SIZE, seed=0):
    """Build the offscreen env of one task. Returns (env, language instruction).

    Slow (6-15 s here: model compilation and the EGL context); build once per task and reuse it for
    every episode (each reset still rebuilds the model from XML: ~3.4 s). `env.seed` sets the placement that
    the next `env.reset()` draws (see reset_to_init_state).
    """
    quiet_robosuite()
    import robosuite.macros
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    # The 180-degree rotation in convert_obs assumes robosuite's default OpenGL convention; a private
    # macros file with "opencv" would already flip the rows, and we would flip twice.
    if robosuite.macros.IMAGE_CONVENTION != "opengl":
        raise RuntimeError(
            f"robosuite IMAGE_CONVENTION is {robosuite.macros.IMAGE_CONVENTION!r}; "
            "the LIBERO datasets were recorded with 'opengl': remove the private macros file"
        )
    suite = get_suite(suite_name)
    task = suite.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=image_size, camera_widths=image_size)
    env.seed(seed)
    return env, task.language


def set_cameras_enabled(env, enabled):
    """Switch the camera observables on or off; off, `env.step` skips rendering and its obs has no images.

    robosuite samples every observable once per control step, at a sub-step set by its own clock; all
    clocks start together, so images and state are taken at the same physics sub-step. Re-enabling an
    observable restarts its clock, so we copy the state observable's clock back: the image is then the
    one that rendering on every step would give (tests/test_libero_env.py checks it bit for bit).
    """
    observables = env.env._observables
    reference = observables["robot0_eef_pos"]
    for name in CAMERAS:
        camera = observables[name]
        if camera.is_enabled() != enabled:
            camera.set_enabled(enabled)
            camera._time_since_last_sample, camera._sampled = (
                reference._time_since_last_sample,
                reference._sampled,
            )


def reset_to_init_state(env, init_state=None, seed=None):
    """Optionally `env.seed(seed)`, then `env.reset()`, then restore one fixed init state (None: keep the
    seeded random placement, as the demonstration generator wants). Returns the raw observation.

    Order matters: reset() re-samples the placement, so calling it after set_init_state would wipe it.
    Seeding matters too: reset() rebuilds the model from XML and draws small offsets of the fixtures
    (stove, cabinet) that the init state does not restore, so without a seed an episode's scene depends
    on how many resets that env has done before (measured: 11% of agentview pixels differ).
    """
    if seed is not None:
        env.seed(seed)
    obs = env.reset()
    if init_state is not None:
        obs = env.set_init_state(init_state)
    return obs


def settle(env, num_steps=NUM_SETTLE_STEPS):
    """Step the settle action while objects drop onto the table; returns the last raw observation."""
    obs = None
    for _ in range(num_steps):
        obs, _, _, _ = env.step(SETTLE_ACTION)
    return obs


def quat_to_axis_angle(quat):
    """(x, y, z, w) unit quaternion -> axis * angle (3,), the rotation part of the dataset state.

    angle = 2 acos(w), axis = xyz / sin(angle / 2); identity (sin ~ 0) maps to zeros. q and -q give
    different vectors (angle vs 2pi - angle): the datasets used this formula as is, so do we.
    """
    x, y, z, w = (float(v) for v in quat)
    w = min(max(w, -1.0), 1.0)
    sin_half = math.sqrt(1.0 - w * w)
    if math.isclose(sin_half, 0.0):
        return np.zeros(3)
    return np.array([x, y, z]) * (2.0 * math.acos(w) / sin_half)


def convert_state(raw_obs):
    """Raw env observation -> the 8-d dataset state: eef pos (3), axis-angle (3), gripper qpos (2)."""
    state = np.concatenate(
        [
            raw_obs["robot0_eef_pos"],
            quat_to_axis_angle(raw_obs["robot0_eef_quat"]),
            raw_obs["robot0_gripper_qpos"],
        ]
    )
    return state.astype(np.float32)  # (8,)


def convert_obs(raw_obs):
    """Raw env observation -> dataset-format frame {key: numpy}: images (H, W, 3) uint8, state (8,).

    The only image operation is the 180-degree rotation (img[::-1, ::-1]), applied exactly once.
    """
    frame = {key: np.ascontiguousarray(raw_obs[cam][::-1, ::-1]) for cam, key in CAMERAS.items()}  # (H, W, 3)
    frame[STATE_KEY] = convert_state(raw_obs)
    return frame


class EpisodeRunner:
    """Runs episodes of one suite chunk by chunk inside one process; keeps one env per task alive.

    start(task_id, trial) -> first frame; run_chunk(actions) executes up to len(actions) steps and
    returns the frame after the last one. With a video path the episode is filmed (which forces
    rendering every step) and written as a GIF when it ends, in this process, so frames never travel.
    """

    def __init__(self, suite_name, seed=0, max_steps=0, image_size=IMAGE_SIZE, settle_steps=NUM_SETTLE_STEPS):
        self.suite_name, self.seed, self.image_size, self.settle_steps = (
            suite_name,
            seed,
            image_size,
            settle_steps,
        )
        self.max_steps = max_steps or SUITE_MAX_STEPS[suite_name]
        self.env, self.task_id, self.init_states = None, None, None

    def start(self, task_id, trial, video_path=None):
        if self.env is None or task_id != self.task_id:
            self.close()
            self.env, self.language = make_env(self.suite_name, task_id, self.image_size, self.seed)
            self.task_id, self.init_states = task_id, get_suite(self.suite_name).get_task_init_states(task_id)
        self.steps, self.video_path, self.frames = 0, video_path, []
        record_video = video_path is not None
        set_cameras_enabled(self.env, record_video)  # no rendering while settling unless filming
        reset_to_init_state(self.env, self.init_states[trial % len(self.init_states)], seed=self.seed + trial)
        for i in range(self.settle_steps):
            set_cameras_enabled(self.env, record_video or i == self.settle_steps - 1)
            raw, _, _, _ = self.env.step(SETTLE_ACTION)
        frame = convert_obs(raw)
        self._film(raw, (None, "settled"))
        return {"frame": frame, "done": False, "success": False, "steps": 0}

    def run_chunk(self, actions, label=(None, "")):
        """Execute actions (n, 7) until done or the step budget; label = (expert id, text) for the video."""
        done, raw = False, None
        n = min(len(actions), self.max_steps - self.steps)
        for i in range(n):
            set_cameras_enabled(self.env, self.video_path is not None or i == n - 1)
            raw, _, done, _ = self.env.step(np.asarray(actions[i], dtype=np.float64))
            self.steps += 1
            self._film(raw, label)
            if done:
                break
        success = bool(done and self.env.check_success())  # LIBERO's done is its success check
        finished = bool(done) or self.steps >= self.max_steps
        # The frame is only needed to plan the next chunk; a finished episode skips the conversion.
        frame = None if finished or raw is None else convert_obs(raw)
        if finished and self.video_path is not None:
            write_gif(self.frames, self.video_path)
        return {"frame": frame, "done": finished, "success": success, "steps": self.steps}

    def _film(self, raw, label):
        if self.video_path is not None:
            frame = convert_obs(raw)  # the images as the policy sees them: agentview | wrist
            self.frames.append((np.concatenate([frame[k] for k in CAMERAS.values()], axis=1), label))

    def close(self):
        if self.env is not None:
            try:
                self.env.close()
            except Exception:  # a crashed env may fail to close; it is dropped anyway
                pass
        self.env, self.task_id = None, None
