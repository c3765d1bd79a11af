"""Exact save/restore of a LIBERO env, for branching rollouts: snapshot(env) -> snap; restore(env, snap).

After restore(env, snap), stepping the env with the same actions gives bit-identical observations, images and
simulator states to the continuation from the moment of the snapshot, however many other steps ran in
between (tests/test_snapshot.py). What a step reads, and so what a snapshot holds:

    MuJoCo's mjData, restored IN PLACE into the live MjData (others hold it: the skill detector reads
        `sim.data._data` directly, so swapping in a new object would leave them reading a stale one):
        mj_setState with mjSTATE_INTEGRATION (qpos, qvel, act, ctrl, time, the solver's warm start
        qacc_warmstart, applied forces, mocap, eq_active, userdata, plugin state: all a step reads,
        since every robosuite step begins with mj_forward), then every model-sized array of a full copy
        (copy.copy = mj_copyData) taken at the snapshot: the derived quantities (xpos, site_xpos,
        sensordata, ...) as they were. They matter to whoever reads them before the next step: robosuite's
        observations are read right after mj_step, whose positions are the ones computed BEFORE the last
        integration, and mj_forward would recompute them at the new qpos. Contacts and constraint rows
        (sized by ncon, nefc) are not copied back: the next mj_forward recomputes them.
    model.site_rgba: LIBERO toggles the alpha of visual sites (a stove's flame) in the model each step
    the robosuite env's counters and caches: timestep (done = timestep >= horizon, 1000 in LIBERO: a
        branch's steps must not count), cur_time, done, _obs_cache (sensor values shared within a step)
    per robot: its recent-value buffers and torques, the controller's goal and cached kinematics, and the
        gripper's current_action, which INTEGRATES the gripper command (+-speed per step): the next
        step's finger force depends on it
    per observable (robosuite's sensors, the cameras included): its sampling clock, sampled flag, delay,
        last value and enabled flag (sim/libero_env.set_cameras_enabled switches the cameras)
    per LIBERO object: object_properties["vis_site_names"] (which visual sites are on)

Each Python piece is copied as its data attributes: numbers, strings, arrays and robosuite's buffers, or
lists/dicts of those; references to the simulator, the XML model or other objects are left alone (they are
the same objects before and after). The snapshot's `pieces` name what was saved; restore(..., leave_out=)
skips pieces, which is how the test shows each one is needed.
"""

import copy

import mujoco
import numpy as np

PIECES = (
    "mjdata",
    "warmstart",
    "site_rgba",
    "env",
    "robots",
    "controllers",
    "grippers",
    "observables",
    "objects",
)


def _array_fields(data) -> tuple:
    """The numpy-array fields of a MuJoCo MjData (qpos ... xquat, 148 in MuJoCo 3.3)."""
    return tuple(n for n in dir(data) if not n.startswith("_") and isinstance(getattr(data, n), np.ndarray))


def _is_data(value) -> bool:
    """True for values a snapshot copies: plain data, not references to live objects (sim, XML, robots)."""
    from robosuite.utils.buffers import Buffer

    if value is None or isinstance(value, (bool, int, float, str, np.ndarray, np.generic, Buffer)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_is_data(v) for v in value)
    if isinstance(value, dict):
        return all(_is_data(v) for v in value.values())
    return False


def _data_attrs(obj) -> dict:
    """A deep copy of obj's data attributes (see _is_data)."""
    return {k: copy.deepcopy(v) for k, v in vars(obj).items() if _is_data(v)}


def _set_attrs(obj, attrs: dict):
    for k, v in attrs.items():
        setattr(obj, k, copy.deepcopy(v))  # a copy: the snapshot stays pristine for the next restore


def _objects(env):
    """The Python objects a step changes, by piece name -> [object]. env: the LIBERO wrapper
    (OffScreenRenderEnv), env.env the robosuite env."""
    inner = env.env
    robots = list(inner.robots)
    return {
        "env": [inner],
        "robots": robots,
        "controllers": [r.controller for r in robots],
        "grippers": [r.gripper for r in robots if r.gripper is not None],
        "observables": list(inner._observables.values()),
    }


INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)  # everything mj_step reads (MuJoCo's docs)
ENV_FIELDS = ("timestep", "cur_time", "done", "_obs_cache")  # the robosuite env's step bookkeeping


def snapshot(env) -> dict:
    """Everything the env's next steps depend on (module docstring). Cheap: ~1 MB, a few ms."""
    inner, sim = env.env, env.env.sim
    objs = _objects(env)
    m, d = sim.model._model, sim.data._data
    state = np.empty(mujoco.mj_stateSize(m, INTEGRATION))
    mujoco.mj_getState(m, d, state, INTEGRATION)
    snap = {
        "mjstate": state,  # what the physics reads
        "mjdata": copy.copy(d),  # mujoco.MjData.__copy__ = mj_copyData: every field, derived ones too
        "site_rgba": np.array(sim.model.site_rgba),
        "env": [{k: copy.deepcopy(getattr(inner, k)) for k in ENV_FIELDS}],
        "objects": {
            name: copy.deepcopy(obj.object_properties.get("vis_site_names"))
            for name, obj in {**inner.objects_dict, **inner.fixtures_dict}.items()
            if hasattr(obj, "object_properties")
        },
    }
    for piece in ("robots", "controllers", "grippers", "observables"):
        snap[piece] = [_data_attrs(o) for o in objs[piece]]
    snap["pieces"] = tuple(p for p in PIECES if p != "warmstart")  # warmstart travels inside mjdata
    return snap


def restore(env, snap: dict, leave_out: tuple = ()):
    """Put env back to the moment of snap. leave_out names pieces (PIECES) to keep as they are now: only
    for showing that each piece is needed ("warmstart" keeps the live qacc_warmstart inside mjdata)."""
    unknown = set(leave_out) - set(PIECES)
    if unknown:
        raise ValueError(f"leave_out={sorted(unknown)}: pieces are {PIECES}")
    inner, sim = env.env, env.env.sim
    if "mjdata" not in leave_out:
        m, d = sim.model._model, sim.data._data
        live_warmstart = np.array(d.qacc_warmstart)
        mujoco.mj_setState(m, d, snap["mjstate"], INTEGRATION)
        saved = snap["mjdata"]
        for name in _array_fields(saved):
            live = getattr(d, name)
            if live.shape == getattr(saved, name).shape:  # arena-sized ones (contacts, efc_*) may differ
                live[...] = getattr(saved, name)
        if "warmstart" in leave_out:
            d.qacc_warmstart[:] = live_warmstart
    if "site_rgba" not in leave_out:
        sim.model.site_rgba[:] = snap["site_rgba"]
    if "env" not in leave_out:
        for k, v in snap["env"][0].items():
            setattr(inner, k, copy.deepcopy(v))
    objs = _objects(env)
    for piece in ("robots", "controllers", "grippers", "observables"):
        if piece not in leave_out:
            if len(objs[piece]) != len(snap[piece]):
                raise ValueError(
                    f"snapshot of another env: {len(snap[piece])} {piece}, this env has {len(objs[piece])}"
                )
            for obj, attrs in zip(objs[piece], snap[piece]):
                _set_attrs(obj, attrs)
    if "objects" not in leave_out:
        for name, obj in {**inner.objects_dict, **inner.fixtures_dict}.items():
            if snap["objects"].get(name) is not None:  # None: an object without visual sites
                obj.object_properties["vis_site_names"] = copy.deepcopy(snap["objects"][name])
