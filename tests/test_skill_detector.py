"""sim/skill_detector.py: its rules on synthetic feature rows (no simulator), and one real scripted
libero_object demonstration, physics only (~150 steps, ~30-60 s here), watched by the detector: its chunk
labels agree with the expert's, holding() follows the object, snapshot/restore round-trips."""

import numpy as np
import pytest

from sim.scripted_expert import SKILL_ID, SKILLS
from sim.skill_detector import COLUMNS, NONE, PICK, SkillDetector, Rules, chunk_majorities, rules

C = {name: i for i, name in enumerate(COLUMNS)}
CHUNK_AGREEMENT = 0.8  # the calibration's held-out target (docs/interventions.md)


def phase(n, cmd, width, eef0, step, kind=PICK, touch=0, over=0, dz=0.1, goal=0.3, obj=(0.0, 0.0, 0.9)):
    """n synthetic rows: the eef moves by `step` (3,) per row from eef0, the rest constant."""
    rows = np.zeros((n, len(COLUMNS)))
    w = np.broadcast_to(np.asarray(width, float), (n,))
    for i in range(n):
        r = rows[i]
        r[C["cmd"]], r[C["width"]], r[C["kind"]], r[C["item"]] = cmd, w[i], kind, 0 if kind != NONE else -1
        r[C["ex"] : C["ez"] + 1] = np.asarray(eef0) + (i + 1) * np.asarray(step)
        r[C["touch"]], r[C["over"]], r[C["dz"]], r[C["goal"]] = touch, over, dz, goal
        r[C["ox"] : C["oz"] + 1] = obj
    return rows


def synthetic_pick():
    """(rows, expected labels) of an idealised pick-and-place of an object at (0, 0, 0.9)."""
    parts, want, eef = [], [], np.array([-0.2, 0.0, 1.1])

    def add(skill, rows):
        nonlocal eef
        parts.append(rows)
        want.extend([SKILL_ID[skill]] * len(rows))
        eef = rows[-1, C["ex"] : C["ez"] + 1]

    add("approach", phase(10, -1, 0.08, eef, [0.02, 0.0, -0.007]))  # towards 5 cm above the object
    add("grasp", phase(6, -1, 0.08, eef, [0.0, 0.0, -0.01], over=1, dz=0.03))  # straight down over it
    add("grasp", phase(5, 1, np.linspace(0.07, 0.04, 5), eef, [0, 0, 0], over=1, touch=2, dz=-0.02))
    add("lift", phase(8, 1, 0.04, eef, [0.0, 0.0, 0.012], touch=2))
    add("transport", phase(10, 1, 0.04, eef, [0.0, 0.02, 0.0], touch=2, goal=0.2))
    add("place", phase(6, 1, 0.04, eef, [0.0, 0.0, -0.01], touch=2, goal=0.01))
    add("release", phase(4, -1, np.linspace(0.045, 0.075, 4), eef, [0, 0, 0], touch=2, goal=0.01))
    add("retract", phase(6, -1, 0.08, eef, [0.0, 0.0, 0.015], kind=NONE))
    return np.concatenate(parts), np.array(want)


def test_rules_label_an_idealised_pick_and_place():
    F, want = synthetic_pick()
    got = rules(F)
    # the first step of a phase may still read the previous one (velocities look two steps back)
    starts = np.r_[0, np.flatnonzero(np.diff(want)) + 1]
    inner = np.ones(len(want), bool)
    inner[np.r_[starts, starts + 1][1:]] = False
    wrong = [(t, SKILLS[want[t]], SKILLS[got[t]]) for t in np.flatnonzero(inner & (got != want))]
    assert not wrong, wrong
    assert (chunk_majorities(got, 5) == chunk_majorities(want, 5)).mean() >= 0.9


def test_rules_are_causal_and_see_holding_and_a_missed_grasp():
    F, want = synthetic_pick()
    full, rng = rules(F), np.random.default_rng(0)
    for t in range(3, len(F) - 3):  # other rows after t (the eef jumping about) change nothing before t
        G = F.copy()
        G[t:, C["ex"] : C["ez"] + 1] += rng.normal(0, 0.05, (len(F) - t, 3))
        assert (rules(G)[:t] == full[:t]).all() and (rules(F[:t]) == full[:t]).all(), t
    # a detector over rows alone (no env): the grasp's fingers close onto nothing (aperture to 0, no touch)
    det = SkillDetector.__new__(SkillDetector)
    det.rules, det.rows = Rules(), list(F)
    assert not det.missed_grasp(0, len(F))
    miss = F.copy()
    closing = np.flatnonzero((F[:, C["cmd"]] > 0) & (F[:, C["width"]] < 0.075))
    miss[closing, C["touch"]], miss[closing, C["width"]] = 0, 0.0
    det.rows = list(miss)
    assert det.missed_grasp(0, len(F)) and not det.missed_grasp(0, closing[0])
    # holding: both fingers on the item with the gripper commanded shut, nothing less
    lifting = F[want == SKILL_ID["lift"]][-1]
    for touch, cmd, width, held in (
        (2, 1, 0.04, True),
        (1, 1, 0.04, False),
        (0, 1, 0.04, False),
        (2, -1, 0.04, False),
        (2, 1, 0.0, False),
    ):
        row = lifting.copy()
        row[C["touch"]], row[C["cmd"]], row[C["width"]] = touch, cmd, width
        det.rows = [row]
        assert det.holding() == held, (touch, cmd, width)


@pytest.fixture(scope="module")
def demo():
    """One physics-only scripted demo of libero_object task 0 with the detector watching every step."""
    pytest.importorskip("libero.libero")
    from sim import demos
    from sim import libero_env as le

    env, _ = le.make_env("libero_object", 0, image_size=64)
    box = {"skill": [], "holding": []}

    def observer(env):
        box["det"] = SkillDetector(env)

        def watch(action, skill):
            box["det"].observe(env, action)
            box["skill"].append(skill)
            box["holding"].append(box["det"].holding())
            if len(box["skill"]) == 50:  # a branch point: its history, and what it said then
                box["snap"], box["labels50"] = box["det"].snapshot(), box["det"].labels()

        return watch

    try:
        _, info = demos.record_episode(env, 60_000 + 110_000, 280, 0.005, render=False, observer=observer)
    finally:
        env.close()
    assert info["success"], info
    return box


def test_detector_agrees_with_the_scripted_chunks(demo):
    det, skill = demo["det"], np.array(demo["skill"])
    assert 60 < len(skill) <= 280
    truth, got = chunk_majorities(skill, 10), chunk_majorities(det.labels(), 10)
    agreement = (truth == got).mean()
    assert agreement >= CHUNK_AGREEMENT, list(zip([SKILLS[i] for i in truth], [SKILLS[i] for i in got]))
    assert [det.chunk_skill(s, s + 10) for s in range(0, len(skill), 10)] == got.tolist()
    assert not det.missed_grasp(0, len(skill))


def test_holding_follows_the_object(demo):
    skill, holding = np.array(demo["skill"]), np.array(demo["holding"])
    transport, retract = skill == SKILL_ID["transport"], skill == SKILL_ID["retract"]
    assert holding[transport].all()  # held all the way across
    assert not holding[retract].any()  # let go after the release
    last_release = np.flatnonzero(skill == SKILL_ID["release"])[-1]
    assert not holding[last_release:].any()
    m = demo["det"].motion(int(np.flatnonzero(transport)[0]), int(np.flatnonzero(transport)[-1]) + 1)
    assert np.linalg.norm(m["object"]) > 0.05  # the object travelled with the eef
    assert np.allclose(m["object"], m["eef"], atol=0.02)


def test_snapshot_restore_round_trips(demo):
    det = demo["det"]
    T = len(det.labels())
    after = det.snapshot()
    det.restore(demo["snap"])  # back to step 50: the later steps are gone, the earlier ones unchanged
    assert len(det.labels()) == 50 and (det.labels() == demo["labels50"]).all()
    assert det.holding() == demo["holding"][49]
    det.rows.append(det.rows[-1])  # a branch that goes on does not touch the snapshot it came from
    det.restore(demo["snap"])
    assert len(det.labels()) == 50
    det.restore(after)
    assert len(det.labels()) == T
