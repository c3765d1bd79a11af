"""What is the robot doing? Simulator state -> the scripted expert's skill vocabulary, step by step.

The interventions (experiments/interventions.py) force an expert for a chunk and ask which skill came out.
A policy rollout has no plan and no labels, only physics, so this reads the skill from the state the way a
person watching would: is the gripper closing, is the object in both fingers, is it going up, sideways,
down onto its target, is the drawer sliding, the knob turning. No learning; the thresholds in `Rules` were
calibrated against the scripted expert's own labels (sim/scripted_expert.py), on placements it never saw:

    MUJOCO_GL=egl python -m sim.skill_detector --calibrate   # 30 episodes, ~5 min on a free core; resumes
    -> docs/skill_detector.json (agreement, Wilson 95%, precision/recall, confusion)
       docs/skill_detector_confusion.png (the held-out chunks' confusion matrix)

Use (after reset and settle):
    det = SkillDetector(env)
    for each step: raw, ... = env.step(action); det.observe(env, action)
    det.labels() (T,) skill ids; det.chunk_skill(0, 10); det.holding(); det.motion(0, 10)

What it reads, from the BDDL goal (Scene, as the expert does): the goal's "items", in the order the expert
does them (open a drawer first, then turn a knob, then pick-and-place or push, close a drawer last):

    (In obj region) / (On obj target)   pick item: obj, its target's position      ("push ..." -> push item)
    (Open region) / (Close region)      drawer item: the drawer's sliding body and joint
    (Turnon fixture)                    knob item: the knob's body and hinge
    (In obj drawer_region), closed      an open item first (the expert opens it before it places); done
                                        once open, and stays done once obj is in

The current item: one the fingers touch (held or being worked on; a pending one first, as a drawer can be
both the one to open and the one to close), else the first whose goal is not met.
One feature row per step (columns in COLUMNS): gripper command and aperture, eef position and wrist turn,
finger contacts with the item, where the eef is relative to the item's box, the item's distance to its
target, its joint position. `rules` turns the rows into labels, causally (step t reads rows <= t), so a
chunk's labels never change when later steps arrive.

Conventions: action[6] = +1 close, -1 open; aperture w = qpos[0] - qpos[1] (0.08 m fully open, 0 closed);
velocities are per control step (20 Hz), v_t = (p_t - p_{t-2}) / 2; positions are world metres.
"""

import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fileio import write_text
from sim.scripted_expert import SKILL_ID, SKILLS
from sim.task_scene import Scene

# kinds of goal item
NONE, PICK, OPEN, CLOSE, TURN, PUSH = range(6)
KIND_NAMES = ("none", "pick", "open", "close", "turn", "push")
# feature row columns
COLUMNS = (
    "cmd",  # action[6]: +1 close, -1 open
    "width",  # gripper aperture qpos[0] - qpos[1], m
    "ex",
    "ey",
    "ez",  # eef position, m
    "rot",  # wrist rotation since the previous step, rad
    "kind",  # the current item's kind (NONE PICK OPEN CLOSE TURN PUSH)
    "item",  # its index in the goal's items (-1: none)
    "touch",  # fingers touching the item's geoms: 0, 1 or 2
    "over",  # 1 when the eef's xy lies over the item's box (2 cm margin)
    "dz",  # eef height above the item's box top, m
    "dist",  # eef distance to the item's box (0 inside), m
    "goal",  # xy distance of the item's body to its target, m (pick/push; nan otherwise)
    "jq",  # the item's joint position (drawer m, knob rad; 0 for objects)
    "ox",
    "oy",
    "oz",  # the item's body position, m
)
C = {name: i for i, name in enumerate(COLUMNS)}


@dataclass
class Rules:
    """Thresholds of `rules` (defaults: calibrated, see docs/interventions.md)."""

    w_open: float = 0.07  # aperture above which the gripper counts as open, m
    w_empty: float = 0.004  # aperture below which closed fingers hold nothing, m
    dw: float = 1.5e-3  # aperture change per step that counts as the fingers moving, m
    v_still: float = 0.001  # eef speed below which the arm counts as still, m/step
    near: float = 0.05  # item within this xy distance of its target: placing, m
    descend: float = 0.06  # over the item and within this height of its top: descending to grasp, m
    reach: float = 0.04  # eef within this distance of an articulated item's body: at the handle, m
    turn: float = 0.01  # wrist rotation per step that counts as turning, rad
    joint: float = 5e-4  # joint motion per step (m or rad) that counts as the joint moving
    lift_xy: float = 0.02  # a lift stays within this xy distance of where the fingers closed, m


PICK_HELD = tuple(SKILL_ID[k] for k in ("grasp", "lift", "transport", "place"))


def rules(F, r=Rules()):
    """(T, len(COLUMNS)) feature rows -> (T,) skill ids. Causal: label t reads rows 0..t only.

    With the gripper commanded closed (cmd > 0):
        fingers still closing                       -> grasp (close/push items: the approach is closed)
        item held (both fingers on it)   pick        -> place if within `near` of its target and not rising
                                                      lift if rising more than moving sideways, else transport
                                         open/turn   -> open / turn
        close item touched or its joint moving      -> close;   push item touched and moving -> push
        otherwise                                   -> approach if heading for the item, else retract
    Commanded open (cmd < 0):
        commanded shut since last fully open        -> release (the fingers are opening)
        over the item, within `descend`, going down
        or touching it                              -> grasp (the descent before the fingers close)
        at an articulated item's handle             -> grasp
        heading for the item                        -> approach, else retract
    A still arm keeps the previous label (a pause is no new skill)."""
    F = np.asarray(F, dtype=float)
    T = len(F)
    out = np.zeros(T, dtype=np.int64)
    if T == 0:
        return out
    e = F[:, C["ex"] : C["ez"] + 1]  # (T, 3)
    o = F[:, C["ox"] : C["oz"] + 1]  # (T, 3)
    prev, closed, released = SKILL_ID["approach"], False, -2  # released: the item let go of (-2: none)
    grasp_xy = e[0, :2]  # where the eef was when the fingers last closed (a lift goes straight up from it)
    for t in range(T):
        f, back = F[t], F[max(t - 2, 0)]
        n = max(min(t, 2), 1)
        v = (e[t] - e[max(t - 2, 0)]) / n  # (3,) eef velocity, m/step
        speed, vxy, vz = np.linalg.norm(v), np.linalg.norm(v[:2]), v[2]
        dw = f[C["width"]] - F[max(t - 1, 0), C["width"]]
        djq = abs(f[C["jq"]] - back[C["jq"]]) / n
        dobj = np.linalg.norm(o[t] - o[max(t - 2, 0)]) / n
        kind, touch, width = int(f[C["kind"]]), f[C["touch"]], f[C["width"]]
        # heading for the item: the eef's distance to its box, or to its body in the table plane, shrinks
        same, eps = f[C["item"]] == back[C["item"]], 0.5 * r.v_still * n
        closer_xy = (
            np.linalg.norm(e[t, :2] - o[t, :2]) < np.linalg.norm(e[max(t - 2, 0), :2] - o[t, :2]) - eps
        )
        heading = kind != NONE and (not same or f[C["dist"]] < back[C["dist"]] - eps or closer_xy)
        # closed: commanded shut since the fingers were last open and still (release lasts until then)
        if f[C["cmd"]] > 0:
            closed, released = True, -2
        elif width > r.w_open and abs(dw) < r.dw:
            closed = False
        if f[C["cmd"]] > 0:
            closing = dw < -r.dw and width > r.w_empty
            in_hand = touch >= 1 and width > r.w_empty  # one finger may lose contact while placing
            if kind in (CLOSE, PUSH):
                moving = touch > 0 or djq > r.joint or (kind == PUSH and dobj > r.v_still and touch > 0)
                label = SKILL_ID["close" if kind == CLOSE else "push"] if moving else None
                if label is None:
                    label = SKILL_ID["approach" if heading else "retract"]
            elif closing:
                label = SKILL_ID["grasp"]
            elif in_hand and kind == PICK:
                if speed < r.v_still and prev in PICK_HELD:
                    label = prev  # a pause while holding (the fingers settling)
                elif f[C["goal"]] < r.near and vz < r.v_still:
                    label = SKILL_ID["place"]
                elif vz > r.v_still and np.linalg.norm(e[t, :2] - grasp_xy) < r.lift_xy:
                    label = SKILL_ID["lift"]
                else:
                    label = SKILL_ID["transport"]
            elif in_hand and kind == OPEN:
                label = SKILL_ID["open"]
            elif in_hand and kind == TURN:
                label = SKILL_ID["turn"]
            else:
                label = SKILL_ID["approach" if heading else "retract"]
        else:
            if closed:
                label = SKILL_ID["release"]
            elif released == f[C["item"]]:
                label = SKILL_ID["retract"]  # away from what was just let go (another item: approach it)
            elif (
                kind == PICK
                and f[C["over"]] > 0
                and f[C["dz"]] < r.descend
                and ((vz < 0 and -vz > vxy) or touch > 0)
            ):
                label = SKILL_ID["grasp"]
            elif kind in (OPEN, TURN) and f[C["dist"]] < r.reach and heading:
                label = SKILL_ID["grasp"]
            else:
                label = SKILL_ID["approach" if heading else "retract"]
        if speed < r.v_still and label in (SKILL_ID["approach"], SKILL_ID["retract"]):
            label = prev  # a still arm: no new motion skill
        if label == SKILL_ID["grasp"]:
            grasp_xy = e[t, :2]
        if label == SKILL_ID["release"] and prev != label:
            released = f[C["item"]]
        out[t] = prev = label
    return out


class SkillDetector:
    """Per-step skill labels of one episode from simulator state (see the module docstring)."""

    def __init__(self, env, rules_=None):
        self.scene, self.rules = Scene(env), rules_ or Rules()
        e = self.scene.e
        m = self.scene.m
        gripper = e.robots[0].gripper
        self.fingers = [
            np.array([m.geom(n).id for n in gripper.important_geoms[side]])
            for side in ("left_finger", "right_finger")
        ]
        self.items = self._items(env)
        self.rows, self.item_pos = [], []  # per step: (len(COLUMNS),), (len(items), 3)
        self._R = None

    # ------------------------------------------------------------------ the goal's items
    def _joint(self, name):
        """(qpos address, body id) of the one joint of a BDDL region's or fixture's object."""
        j = self.scene.joint(name)
        return int(self.scene.e.sim.model.jnt_qposadr[j]), int(self.scene.m.jnt_bodyid[j])

    def _items(self, env):
        """The goal as items [{kind, name, body, geoms, target, qadr, done()}], in the expert's order."""
        e, scene = self.scene.e, self.scene
        push = "push" in env.language_instruction.lower()
        items = []
        for g in e.parsed_problem["goal_state"]:
            pred, args = g[0], tuple(g[1:])

            def met(g=g):
                return bool(e._eval_predicate(g))

            if pred in ("in", "on"):
                obj, target = args
                site = e.object_sites_dict.get(target)
                if pred == "in" and site is not None and getattr(site, "joints", None):
                    qadr, body = self._joint(target)
                    st = e.object_states_dict[target]
                    # opened for the "in" goal: done once open, and stays done once the object is in (then
                    # the drawer may be closed again)

                    def opened(st=st, met=met):
                        return bool(st.is_open() or met())

                    items.append(dict(kind=OPEN, prio=0, name=target, body=body, qadr=qadr, done=opened))
                items.append(
                    dict(
                        kind=PUSH if push else PICK,
                        prio=2,
                        name=obj,
                        body=int(e.obj_body_id[obj]),
                        target=target,
                        qadr=None,
                        done=met,
                    )
                )
            elif pred in ("open", "close"):
                qadr, body = self._joint(args[0])
                items.append(
                    dict(
                        kind=OPEN if pred == "open" else CLOSE,
                        prio=0 if pred == "open" else 3,
                        name=args[0],
                        body=body,
                        qadr=qadr,
                        done=met,
                    )
                )
            elif pred == "turnon":
                qadr, body = self._joint(args[0])
                items.append(dict(kind=TURN, prio=1, name=args[0], body=body, qadr=qadr, done=met))
            else:
                raise ValueError(f"goal ({' '.join(g)}): the detector knows no skill for it")
        items.sort(key=lambda it: it["prio"])  # stable: the goal's order within a priority
        for it in items:
            it["geoms"] = np.array(
                scene.body_geoms(it["body"]) if it["qadr"] is not None else scene.geoms(it["name"])
            )
        return items

    # ------------------------------------------------------------------ one step
    def _touch(self, geoms):
        """How many fingers (0-2) touch any of `geoms`."""
        d = self.scene.d
        n = d.ncon
        if n == 0:
            return 0
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        count = 0
        for finger in self.fingers:
            hit = (np.isin(g1, finger) & np.isin(g2, geoms)) | (np.isin(g2, finger) & np.isin(g1, geoms))
            count += bool(hit.any())
        return count

    def observe(self, env, action):
        """Append the feature row of the state after env.step(action)."""
        e, scene, d = self.scene.e, self.scene, self.scene.d
        eef = np.array(d.site_xpos[e.robots[0].eef_site_id])
        R = np.array(d.site_xmat[e.robots[0].eef_site_id]).reshape(3, 3)
        # the angle of the rotation R_prev^T R: arccos((trace - 1) / 2)
        rot = 0.0 if self._R is None else float(np.arccos(np.clip((np.trace(self._R.T @ R) - 1) / 2, -1, 1)))
        self._R = R
        qpos = d.qpos[e.robots[0]._ref_gripper_joint_pos_indexes]
        width = float(qpos[0] - qpos[1])
        touches = [self._touch(it["geoms"]) for it in self.items]
        pos = np.array([d.xpos[it["body"]] for it in self.items]).reshape(-1, 3)
        # the current item: one the fingers touch, else the first whose goal is not met; a touched pending
        # one first, since one body can be two items (a drawer opened for "in", then closed)
        touched = [i for i, k in enumerate(touches) if k > 0]
        pending = (i for i, it in enumerate(self.items) if not it["done"]())  # lazy: this runs every step
        cur = next((i for i in touched if not self.items[i]["done"]()), None)
        if cur is None:
            cur = touched[0] if touched else next(pending, None)
        row = np.zeros(len(COLUMNS))
        row[C["cmd"]], row[C["width"]], row[C["ex"] : C["ez"] + 1], row[C["rot"]] = action[6], width, eef, rot
        row[C["item"]], row[C["goal"]] = -1, np.nan
        if cur is not None:
            it = self.items[cur]
            lo, hi = scene.boxes(it["geoms"])[:, 0].min(0), scene.boxes(it["geoms"])[:, 1].max(0)
            row[C["kind"]], row[C["item"]], row[C["touch"]] = it["kind"], cur, touches[cur]
            row[C["over"]] = float(np.all(eef[:2] > lo[:2] - 0.02) and np.all(eef[:2] < hi[:2] + 0.02))
            row[C["dz"]] = eef[2] - hi[2]
            row[C["dist"]] = np.linalg.norm(eef - np.clip(eef, lo, hi))
            if "target" in it:
                row[C["goal"]] = np.linalg.norm(pos[cur, :2] - scene.pos(it["target"])[:2])
            if it["qadr"] is not None:
                row[C["jq"]] = d.qpos[it["qadr"]]
            row[C["ox"] : C["oz"] + 1] = pos[cur]
        self.rows.append(row)
        self.item_pos.append(pos)

    # ------------------------------------------------------------------ reading it back
    def features(self):
        return np.array(self.rows).reshape(-1, len(COLUMNS))  # (T, len(COLUMNS))

    def labels(self):
        """(T,) per-step skill ids (SKILL_ID) of everything observed so far."""
        return rules(self.features(), self.rules)

    def chunk_skill(self, start, end):
        """The majority per-step label over steps [start, end); ties: the lowest id (as skill_chunks)."""
        window = self.labels()[start:end]
        if len(window) == 0:
            raise ValueError(f"chunk [{start}, {end}) is empty: {len(self.rows)} steps observed")
        return int(np.bincount(window).argmax())

    def holding(self):
        """The task's current item is in both fingers now (an object held, a handle or knob gripped)."""
        if not self.rows:
            return False
        f = self.rows[-1]
        return bool(
            f[C["cmd"]] > 0
            and f[C["touch"]] >= 2
            and f[C["width"]] > self.rules.w_empty
            and f[C["kind"]] in (PICK, OPEN, TURN)
        )

    def missed_grasp(self, start, end):
        """A grasp attempt in [start, end) that did not end holding: the command turns to close (a rising
        edge of cmd > 0) on a graspable item, and when the fingers stop (or the command turns back, or the
        observed steps end) fewer than two fingers touch it or they closed on nothing."""
        F, r = self.features(), self.rules
        end = min(end, len(F))
        for t in range(max(start, 0), end):
            f = F[t]
            rising = f[C["cmd"]] > 0 and (t == 0 or F[t - 1, C["cmd"]] <= 0)
            if not rising or f[C["kind"]] not in (PICK, OPEN, TURN):
                continue
            s = t
            while (
                s + 1 < len(F)
                and F[s + 1, C["cmd"]] > 0
                and (s - t < 3 or F[s, C["width"]] - F[s + 1, C["width"]] > r.dw)
            ):
                s += 1  # until the fingers stop closing
            g = F[s]
            if g[C["touch"]] < 2 or g[C["width"]] <= r.w_empty:
                return True
        return False

    def motion(self, start, end):
        """What moved over [start, end): {"eef": [dx, dy, dz], "object": [dx, dy, dz] of the item current at
        `start` (zeros when none), "gripper": aperture change}, from the row before `start` (or `start`)."""
        F = self.features()
        if not 0 <= start < end <= len(F):
            raise ValueError(f"motion({start}, {end}): need 0 <= start < end <= {len(F)} observed steps")
        a = max(start - 1, 0)
        item = int(F[start, C["item"]])
        obj = self.item_pos[end - 1][item] - self.item_pos[a][item] if item >= 0 else np.zeros(3)
        return {
            "eef": (F[end - 1, C["ex"] : C["ez"] + 1] - F[a, C["ex"] : C["ez"] + 1]).tolist(),
            "object": np.asarray(obj).tolist(),
            "gripper": float(F[end - 1, C["width"]] - F[a, C["width"]]),
        }

    def snapshot(self):
        """Its history (cheap: the rows are immutable arrays; the lists are copied)."""
        return (list(self.rows), list(self.item_pos), self._R)

    def restore(self, s):
        self.rows, self.item_pos, self._R = list(s[0]), list(s[1]), s[2]


# ---------------------------------------------------------------------------------------------- calibration
@dataclass
class CalibrateConfig:
    calibrate: bool = False  # run the calibration (the only thing this script does)
    sets: str = "libero_object:all;libero_10:0,2,3,6,7"  # suite:tasks; ';' between sets
    episodes: int = 1  # fresh placements per task in each seed set (tune, held-out): 2 x 15 tasks
    tune_seed: int = 50_000  # sim/demos.py --seed of the tuning placements
    heldout_seed: int = 60_000  # sim/demos.py --seed of the held-out placements
    n_action_steps: int = 10  # chunk length, as the policy replans
    noise: float = 0.005  # the expert's waypoint noise, m (sim/demos.py's default)
    staging: str = "runs/skill_detector_calib"  # one .npz per episode (features, scripted skills): resumable
    out: str = "docs/skill_detector.json"  # the report; the confusion heatmap beside it (_confusion.png)
    tune: bool = True  # grid-search a few thresholds on the tuning set (else: the Rules defaults)
    record: bool = True  # false: score only what is staged, and list the episodes still missing


def _record(cfg, suite, task_id, seed, path):
    """One physics-only scripted episode with a detector watching -> path (.npz), atomically."""
    from sim import demos
    from sim import libero_env as le

    if _ENV.get("key") != (suite, task_id):
        if "env" in _ENV:
            _ENV.pop("env").close()
        _ENV["env"], _ = le.make_env(suite, task_id, image_size=64)
        _ENV["key"] = (suite, task_id)
    env, box = _ENV["env"], {}

    def observer(env):
        box["det"], box["skill"] = SkillDetector(env), []

        def watch(action, skill):
            box["det"].observe(env, action)
            box["skill"].append(skill)

        return watch

    _, info = demos.record_episode(
        env, seed, le.SUITE_MAX_STEPS[suite], cfg.noise, render=False, observer=observer
    )
    det = box.get("det")
    if det is None or not box["skill"]:
        info["steps"] = 0
        features, item_pos = np.zeros((0, len(COLUMNS))), np.zeros((0, 0, 3))
    else:
        features, item_pos = det.features(), np.array(det.item_pos)
    tmp = str(path) + ".tmp.npz"
    np.savez(
        tmp,
        features=features,
        item_pos=item_pos,
        skill=np.asarray(box.get("skill", []), np.int64),
        info=json.dumps({**info, "suite": suite, "task": task_id, "seed": seed}),
    )
    os.replace(tmp, path)


_ENV = {}  # the env of the task being recorded, reused across its episodes


def _episodes(cfg):
    """[(set name, suite, task, seed, staged path)]: every episode of both seed sets."""
    from sim import demos
    from sim import libero_env as le
    import cli

    out = []
    for part in filter(None, cfg.sets.split(";")):
        suite, _, tasks = part.partition(":")
        if suite not in demos.SUITES:
            raise SystemExit(f"--sets={cfg.sets}: unknown suite {suite!r}; choose from {demos.SUITES}")
        for t in cli.parse_ids(tasks or "all", le.get_suite(suite).get_num_tasks()):
            for name, base in (("tune", cfg.tune_seed), ("heldout", cfg.heldout_seed)):
                dc = demos.DemoConfig(seed=base)
                for a in range(cfg.episodes):
                    seed = demos.placement_seed(dc, suite, t, a)
                    out.append(
                        (name, suite, t, seed, Path(cfg.staging) / f"{demos.stage_name(suite, t, seed)}.npz")
                    )
    return out


def chunk_majorities(labels, n):
    """Majority label of each chunk [s, s + n), s = 0, n, 2n, ... (ties: the lowest id, as chunk_labels)."""
    from analysis.skill_chunks import chunk_labels

    labels = np.asarray(labels, dtype=np.int64)
    starts = np.arange(0, len(labels), n)
    return chunk_labels(labels, np.zeros(len(labels), np.int64), starts, n)[0]


def score(eps, n, r):
    """(chunk truth, chunk detected, step truth, step detected) pooled over episodes [(features, skill)]."""
    ct, cd, st, sd = [], [], [], []
    for F, skill in eps:
        det = rules(F, r)
        ct.append(chunk_majorities(skill, n))
        cd.append(chunk_majorities(det, n))
        st.append(skill)
        sd.append(det)
    return tuple(np.concatenate(x) if x else np.zeros(0, np.int64) for x in (ct, cd, st, sd))


def tune(eps, n):
    """Coordinate search over a few thresholds for the best chunk agreement on `eps` (two sweeps)."""
    grid = {
        "w_open": [0.06, 0.065, 0.07, 0.075],
        "v_still": [0.001, 0.002, 0.003, 0.005],
        "near": [0.02, 0.03, 0.05, 0.08],
        "descend": [0.06, 0.09, 0.12, 0.16],
        "reach": [0.02, 0.04, 0.06, 0.1],
        "dw": [2e-4, 4e-4, 8e-4, 1.5e-3],
    }
    best = Rules()
    for _ in range(2):
        for key, values in grid.items():
            scores = []
            for v in values:
                ct, cd, _, _ = score(eps, n, dataclasses.replace(best, **{key: v}))
                scores.append((np.mean(ct == cd), -abs(v - getattr(Rules(), key)), v))
            best = dataclasses.replace(best, **{key: max(scores)[2]})
    return best


def report_block(truth, det, k):
    """Agreement (Wilson 95%), per-skill precision/recall with their n, and the confusion matrix."""
    from analysis.proportions import wilson

    S = len(SKILLS)
    conf = np.bincount(truth * S + det, minlength=S * S).reshape(S, S)  # rows: scripted, columns: detected
    hits = int(np.trace(conf))
    per = {}
    for i, name in enumerate(SKILLS):
        tp, n_true, n_det = int(conf[i, i]), int(conf[i].sum()), int(conf[:, i].sum())
        if n_true or n_det:
            per[name] = {
                "n": n_true,
                "detected": n_det,
                "precision": tp / n_det if n_det else None,
                "recall": tp / n_true if n_true else None,
            }
    return {
        "what": k,
        "n": int(len(truth)),
        "agreement": hits / max(len(truth), 1),
        "wilson95": wilson(hits, len(truth)),
        "per_skill": per,
        "confusion": conf.tolist(),
    }


def plot_confusion(conf, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conf = np.asarray(conf)
    keep = np.flatnonzero(conf.sum(0) + conf.sum(1))  # skills that occur
    c = conf[np.ix_(keep, keep)]
    norm = c / np.maximum(c.sum(1, keepdims=True), 1)  # row-normalised: recall on the diagonal
    names = [SKILLS[i] for i in keep]
    fig, ax = plt.subplots(figsize=(7, 6))
    im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for i in range(len(keep)):
        for j in range(len(keep)):
            if c[i, j]:
                ax.text(
                    j,
                    i,
                    str(c[i, j]),
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="white" if norm[i, j] > 0.5 else "black",
                )
    ax.set_xticks(range(len(keep)), names, rotation=45, ha="right")
    ax.set_yticks(range(len(keep)), names)
    ax.set_xlabel("detected (sim/skill_detector.py)")
    ax.set_ylabel("scripted (sim/scripted_expert.py)")
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label="fraction of the row")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def calibrate(cfg, argv):
    from tqdm import tqdm

    os.makedirs(cfg.staging, exist_ok=True)
    eps = _episodes(cfg)
    todo = [e for e in eps if not e[4].exists()] if cfg.record else []
    t0 = time.time()
    try:
        for name, suite, t, seed, path in tqdm(todo, desc="calibration episodes", unit="ep"):
            _record(cfg, suite, t, seed, path)
    finally:
        if "env" in _ENV:
            _ENV.pop("env").close()
    wall = time.time() - t0
    data = {"tune": [], "heldout": []}
    infos, missing = [], []
    for name, suite, t, seed, path in eps:
        if not path.exists():
            missing.append({"set": name, "suite": suite, "task": t, "seed": seed})
            continue
        with np.load(path) as z:
            info = json.loads(str(z["info"]))
            infos.append({**info, "set": name})
            if len(z["skill"]):
                data[name].append((z["features"], z["skill"]))
    r = tune(data["tune"], cfg.n_action_steps) if cfg.tune else Rules()
    out = {
        "command": "python -m sim.skill_detector " + " ".join(argv),
        "config": dataclasses.asdict(cfg),
        "rules": dataclasses.asdict(r),
        "seed_rule": SEED_RULE,
    }
    for name in ("tune", "heldout"):
        ct, cd, st, sd = score(data[name], cfg.n_action_steps, r)
        out[name] = {
            "chunks": report_block(ct, cd, "chunk majority"),
            "steps": report_block(st, sd, "per step"),
            "episodes": len(data[name]),
        }
    from eval_libero import package_versions

    out["episodes"] = [
        {k: i.get(k) for k in ("set", "suite", "task", "seed", "steps", "success")} for i in infos
    ]
    out["missing_episodes"] = missing  # not recorded yet (--record=false): rerun without it to finish
    out["versions"] = package_versions()
    out["wall_seconds_recording_this_run"] = wall
    out["wall_seconds_all_episodes"] = sum(i.get("seconds", 0.0) for i in infos)  # each recorded once
    write_text(cfg.out, json.dumps(out, indent=1))
    h = out["heldout"]["chunks"]
    plot_confusion(
        h["confusion"],
        cfg.out.replace(".json", "_confusion.png"),
        f"held-out chunks (n={h['n']}): agreement {h['agreement']:.3f} "
        f"[{h['wilson95'][0]:.3f}, {h['wilson95'][1]:.3f}]",
    )
    for name in ("tune", "heldout"):
        for k in ("chunks", "steps"):
            b = out[name][k]
            print(
                f"{name:>8} {k:<7} n={b['n']:<6} agreement {b['agreement']:.3f} "
                f"[{b['wilson95'][0]:.3f}, {b['wilson95'][1]:.3f}]"
            )
    print(f"wrote {cfg.out}; rules {out['rules']}")


SEED_RULE = (
    "placement seed = sim/demos.placement_seed with --seed=tune_seed (50000) or heldout_seed (60000): "
    "100000 * suite index + seed + 10000 + 1000 * task + attempt, attempt < episodes; the training demos use "
    "--seed=0 and the offline test sets --seed=500 (experiments/recipe.py), i.e. seeds < "
    "100000*suite + 21000 for any attempt < 1000, so no placement is shared"
)


def main(argv):
    import cli

    cfg = cli.parse(CalibrateConfig, argv, doc=__doc__)
    if not cfg.calibrate:
        raise SystemExit("nothing to do: pass --calibrate (see -h)")
    if cfg.episodes < 1 or cfg.n_action_steps < 1:
        raise SystemExit("--episodes and --n-action-steps must be >= 1")
    if cfg.tune_seed == cfg.heldout_seed:
        raise SystemExit("--tune-seed and --heldout-seed must differ: the held-out set must be disjoint")
    calibrate(cfg, argv)


if __name__ == "__main__":
    main(sys.argv[1:])
