"""A scripted LIBERO expert: the task's BDDL goal -> named primitives -> delta-EEF actions at 20 Hz.

The expert cheats on purpose: it reads object poses and collision geometry from the simulator
(privileged state), so it needs no learning and every frame it produces carries a ground-truth skill
label. sim/demos.py records its episodes as a LeRobot dataset; analysis/alignment.py compares a MoE router's
expert choices with these labels.

    BDDL goal (env.parsed_problem["goal_state"])       plan                       skills (per frame)
      (In obj basket_1_contain_region)            pick(obj) + place(target)     approach grasp lift
      (On obj plate_1) / (On obj stove_cook_region)                             transport place release
                                                                                retract
      (Open cabinet_top_region)                   open the drawer (pull)        approach grasp open release
                                                                                retract
      (Close cabinet_bottom_region)               close it (push)               approach close retract
      (Turnon flat_stove_1)                       turn the knob                 approach grasp turn release
                                                                                retract
      (On plate_1 stove_front_region), "push ..."  push the plate               approach push retract

Action convention (robosuite OSC_POSE, the LIBERO datasets' [-1, 1]):
    action[:3]  = delta eef position / 0.05 m      (1.0 asks for 5 cm this step; the controller lags)
    action[3:6] = delta axis-angle (world) / 0.5 rad
    action[6]   = gripper: +1 close, -1 open
Each primitive servoes the eef to a waypoint with a proportional law, a = clip(dp / 0.05), holding a
top-down orientation turned by a yaw; it ends at the waypoint or when the arm stops moving (blocked).
Grasps, place points and wrist yaws are chosen among candidates by scene.hand_cost (what the hand would
hit); placements onto regions and into slots are closed-loop on the held object's own position.

Success over 10 fresh placements per task (sim/demos.py --render=false; the env's own check; this code,
2026-12-18: docs/expert_success.json):
    libero_object   all 10 tasks 100%
    libero_spatial  100% except task 4 (bowl in the open drawer, 60%) and task 6 (90%)
    libero_goal     tasks 0 1 6 7 8 9 100%, 2 (wine bottle on the cabinet) 90%, 4 (bowl on the cabinet,
                    a rim grip that swings on the long carry) 50%; not covered: 3 (the opened top drawer
                    ends 1-2 cm from the bowl, no top-down rim grasp clears it), 5 (push: the fingertips
                    ride over the plate's low rim, the hand meets the cabinet's handles behind it)
    libero_10       tasks 0 2 3 6 7 100%, 4 90%, 1 80%, 5 (book into the caddy slot) 50%, 8 (two moka pots
                    by the handle, 520-step budget) 50%; not covered: 9 (mug into the microwave: a roofed
                    cavity needs a sideways insertion, and a door hinge to close)
"""

import numpy as np
import robosuite.utils.transform_utils as T

from sim.task_scene import Scene, hand_cost, wrap_yaw

SKILLS = (
    "approach",
    "grasp",
    "lift",
    "transport",
    "place",
    "release",
    "retract",
    "open",
    "close",
    "turn",
    "push",
)
SKILL_ID = {name: i for i, name in enumerate(SKILLS)}
POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE output_max: metres and radians per step at |action| = 1
RIM_OBJECTS = ("bowl", "mug", "ramekin")  # grasped by the rim: one finger inside, one outside


class Unsupported(Exception):
    """The goal needs a primitive this expert does not have (the task is skipped, with this reason)."""


class ScriptedExpert:
    """Scripted expert for one episode. `plan(obs)` is a generator of (skill id, action (7,)); send it the
    env's raw observation after each step. rng draws the waypoint noise (std `noise` metres) and the
    free choices (approach and lift heights), so two seeds give two different demonstrations."""

    def __init__(self, env, rng, noise=0.005):
        self.scene, self.rng, self.noise = Scene(env), rng, noise
        self.goal = [tuple(g) for g in env.env.parsed_problem["goal_state"]]  # e.g. [("in", obj, region)]
        self.instruction = env.language_instruction.lower()  # "push the plate ..." asks for a push
        self.obs, self.yaw, self.q_down, self.q_target, self.slots = None, 0.0, None, None, {}

    # ------------------------------------------------------------------ servoing
    def set_yaw(self, yaw):
        """Top-down orientation: the reset pose (gripper pointing down) turned by `yaw` about world z."""
        self.yaw = yaw
        self.q_target = T.quat_multiply(T.axisangle2quat(np.array([0.0, 0.0, yaw])), self.q_down)

    def _rot_error(self):
        dq = T.quat_multiply(self.q_target, T.quat_inverse(self.obs["robot0_eef_quat"]))  # world-frame error
        return T.quat2axisangle(-dq if dq[3] < 0 else dq)  # (3,), the short way round

    def _action(self, target, grip):
        dp = target - self.obs["robot0_eef_pos"]
        return np.r_[np.clip(dp / POS_SCALE, -1, 1), np.clip(self._rot_error() / ROT_SCALE, -1, 1), grip]

    def move(self, skill, target, grip, tol=0.01, max_steps=80, yaw=None, speed=1.0):
        """Servo the eef to `target` (3,) and the orientation target, gripper command `grip`; stop when
        both are reached or when the arm stops making progress (blocked by contact). speed < 1 caps
        the step, for pushing and pulling."""
        if yaw is not None:
            self.set_yaw(yaw)
        trail = []
        for _ in range(max_steps):
            p, angle = self.obs["robot0_eef_pos"].copy(), np.linalg.norm(self._rot_error())
            trail.append((p, angle))
            if np.linalg.norm(target - p) < tol and angle < 0.05:
                return
            if (
                len(trail) > 8
                and np.linalg.norm(p - trail[-8][0]) < 0.002
                and abs(angle - trail[-8][1]) < 0.02
            ):
                return
            a = self._action(target, grip)
            a[:3] *= speed
            self.obs = yield SKILL_ID[skill], a

    def hold(self, skill, grip, min_steps=4, max_steps=20):
        """Keep the eef still while the gripper closes (+1) or opens (-1), until the fingers stop (and,
        opening, are apart: the gripper ramps its command, so the fingers start moving a few steps late)."""
        target, prev = self.obs["robot0_eef_pos"].copy(), None
        for i in range(max_steps):
            width = self.obs["robot0_gripper_qpos"][0] - self.obs["robot0_gripper_qpos"][1]  # 0.08 open
            settled = prev is not None and abs(width - prev) < 5e-4 and (grip > 0 or width > 0.07)
            if i >= min_steps and settled:
                return
            prev = width
            self.obs = yield SKILL_ID[skill], self._action(target, grip)

    def jitter(self, p, scale=1.0):
        return p + self.rng.normal(0.0, self.noise * scale, 3)

    # ------------------------------------------------------------------ grasp selection
    def grasp_pose(self, obj):
        """(eef position (3,), yaw) of a top-down grasp of `obj`: the least obstructed of a few candidates."""
        lo, hi = self.scene.box(obj)
        centre = (lo + hi) / 2
        if any(k in obj for k in RIM_OBJECTS):
            # Each wall geom near the top is a candidate, fingers along the radius. Taken from the geoms,
            # not from an assumed circle, so a bowl tilted on a ramekin is still gripped at its rim.
            boxes, z, cands = self.scene.geom_boxes(obj), hi[2] - 0.024, []
            for b in boxes[boxes[:, 1, 2] > hi[2] - 0.012]:
                p = (b[0, :2] + b[1, :2]) / 2
                r = np.linalg.norm(p - centre[:2])
                if r > 0.02:
                    radial = (p - centre[:2]) / r
                    cands.append((p - 0.004 * radial, np.arctan2(-radial[0], radial[1]), z, None))
        else:
            # Boxes and bottles: fingers across the narrow side, slid along the long side if a neighbour
            # is in the way of the hand; round objects try six yaws.
            boxes = self.scene.geom_boxes(obj)
            long_yaw, narrow, wide = self.scene.footprint(boxes)
            z = hi[2] - np.clip(0.5 * (hi[2] - lo[2]), 0.01, 0.035)
            if hi[2] - lo[2] > 0.15:  # a wine bottle: as deep as the fingers reach (the hand is 4 cm up)
                z = hi[2] - 0.04
            long_axis = np.array([np.cos(long_yaw), np.sin(long_yaw)])
            if wide > 1.25 * narrow:
                yaws = [long_yaw + d for d in (0.0, -0.3, 0.3)]  # fingers along the narrow axis
                shifts = np.linspace(-1, 1, 5) * max(0.0, wide / 2 - 0.015)
            else:
                yaws, shifts = list(np.linspace(-np.pi / 2, np.pi / 2, 6, endpoint=False)), [0.0]
            cands = (
                [(centre[:2] + s * long_axis, y, z, None) for y in yaws for s in shifts]
                if narrow < 0.075
                else []
            )
            if (
                not cands
            ):  # wider than the open gripper (a moka pot): grasp a thin part near the top, a handle
                for i, b in enumerate(boxes):
                    y, n, _ = self.scene.footprint(b[None])
                    if n < 0.03 and b[1, 2] > hi[2] - 0.04:
                        cands.append(((b[0, :2] + b[1, :2]) / 2, y, b[1, 2] - 0.012, i))
        others = self.scene.obstacles({obj})
        costs = []
        for xy, y, zc, part in cands:
            obstacles = others
            if (
                part is not None
            ):  # the object's own other parts are obstacles too, except those touching the part
                b = boxes[part]
                apart = np.any(
                    (boxes[:, 0, :2] > b[1, :2] + 0.003) | (boxes[:, 1, :2] < b[0, :2] - 0.003), axis=1
                )
                obstacles = np.concatenate([others, boxes[apart]])
            costs.append(
                hand_cost(xy, y, zc, obstacles)
                + 0.01 * abs(wrap_yaw(y))
                + 0.1 * np.linalg.norm(xy - centre[:2])
            )
        if not cands:
            raise Unsupported(f"no top-down grasp of {obj}: wider than the gripper and no thin part on top")
        xy, yaw, z, _ = cands[int(np.argmin(costs))]
        return np.array([xy[0], xy[1], z]), wrap_yaw(yaw)

    # ------------------------------------------------------------------ pick and place
    def pick(self, obj):
        """approach (above the grasp) -> grasp (descend, close) -> lift."""
        g, yaw = self.grasp_pose(obj)
        g = self.jitter(g)
        above = g + [0, 0, self.rng.uniform(0.06, 0.10)]
        eef = self.obs["robot0_eef_pos"]
        safe = self._tallest_between(eef[:2], g[:2], {obj}) + 0.06  # the hand clears what lies on the way
        if safe > above[2] + 0.01:  # over the obstacles first, then straight down
            yield from self.move("approach", np.r_[g[:2], safe], -1, tol=0.02, yaw=yaw)
        yield from self.move("approach", above, -1, yaw=yaw)
        lo, hi = self.scene.box(obj)
        tall = hi[2] - lo[2] > 0.15  # a wine bottle, held near its top: go down slowly, carry it slowly
        yield from self.move("grasp", g, -1, tol=0.006, max_steps=40, speed=0.5 if tall else 1.0)
        yield from self.hold("grasp", 1)
        eef = self.obs["robot0_eef_pos"].copy()
        self.hang = eef[2] - self.scene.box(obj)[0][2]  # how far the object hangs below the eef
        self.offset = eef - self.scene.pos(obj)  # eef relative to the object's body
        # these grips slip if jerked
        self.carry_speed = 0.6 if any(k in obj for k in RIM_OBJECTS) or tall else 1.0
        yield from self.move(
            "lift", eef + [0, 0, self.rng.uniform(0.10, 0.14)], 1, tol=0.015, speed=self.carry_speed
        )

    def place_xy(self, obj, target, rest_z, inside):
        """Where the held object's body goes: over an object's body (On tests 3 cm), or the least
        obstructed point of a site region (a drawer half under its cabinet, a shelf)."""
        centre = self.scene.pos(target)[:2]
        if target not in self.scene.e.object_sites_dict:
            return centre
        lo, hi = self.scene.box(target)
        k, n = self.slots.get((obj, target), (0, 1))  # two objects for one region: one half each
        if n > 1:
            axis = int(np.argmax(hi[:2] - lo[:2] + [0, 1e-6]))
            size = (hi[axis] - lo[axis]) / n
            lo[axis], hi[axis] = lo[axis] + k * size, lo[axis] + (k + 1) * size
            centre = (lo[:2] + hi[:2]) / 2
        lo_o, hi_o = self.scene.box(obj)
        half, body = (hi_o[:2] - lo_o[:2]) / 2, self.scene.pos(obj)[:2] - (lo_o[:2] + hi_o[:2]) / 2
        # into a container the whole object must fit (a drawer's walls); onto a region, only its body
        margin = (
            np.minimum(half + 0.005, (hi[:2] - lo[:2]) / 2)
            if inside
            else np.minimum(0.03, (hi[:2] - lo[:2]) / 4)
        )
        gx, gy = [np.linspace(lo[i] + margin[i], hi[i] - margin[i], 5) + body[i] for i in (0, 1)]
        cands = np.array([(x, y) for x in gx for y in gy])  # (25, 2) positions of the object's body
        obstacles, z = self.scene.obstacles({obj}), rest_z + self.hang
        # the held object must not land on what is already there (the first of two moka pots)
        others = [
            self.scene.box(n) for n in self.scene.e.objects_dict if n not in (obj, self.scene.parent(target))
        ]
        others = [(l[:2], h[:2]) for l, h in others if h[2] > rest_z + 0.01]

        def overlap(c):  # area shared by the object's footprint at c and the others'
            a, b = c - body - half, c - body + half
            return sum(np.prod(np.clip(np.minimum(b, h) - np.maximum(a, l), 0, None)) for l, h in others)

        costs = [
            hand_cost(c + self.offset[:2], self.yaw, z, obstacles)
            + np.linalg.norm(c - centre)
            + 100 * overlap(c)
            for c in cands
        ]
        return cands[int(np.argmin(costs))]

    def place(self, obj, target, inside):
        """transport (over the target, above everything on the way) -> place (lower) -> release -> retract."""
        lo, hi = self.scene.box(target)
        rest = lo[2] + 0.01 if inside else hi[2]  # into a region: near its floor; onto: its top
        site = self.scene.e.object_sites_dict.get(target)
        slot = site is not None and max(site.size[:2]) > 1.5 * min(
            site.size[:2]
        )  # a caddy compartment, a rack
        if slot:
            axes = self.scene.e.sim.data.get_site_xmat(target)[:, :2]  # turn the object's long side along it
            slot_axis = axes[:, int(np.argmax(site.size[:2]))]
            obj_yaw, narrow, wide = self.scene.footprint(self.scene.geom_boxes(obj))
            if wide > 1.3 * narrow:
                turn = wrap_yaw(np.arctan2(slot_axis[1], slot_axis[0]) - obj_yaw)
                c, s = np.cos(turn), np.sin(turn)
                # the grip turns with the wrist
                self.offset[:2] = np.array([[c, -s], [s, c]]) @ self.offset[:2]
                self.set_yaw(self.yaw + turn)
        xy = self.place_xy(obj, target, rest, inside) + self.offset[:2]  # eef over the object's destination
        eef = self.obs["robot0_eef_pos"]
        path_top = max(hi[2], eef[2] - self.hang, self._tallest_between(eef[:2], xy, {obj}))
        travel = np.r_[xy, max(path_top + 0.03 + self.hang, eef[2])]
        yield from self.move(
            "transport",
            travel if slot else self.jitter(travel, 0.5),
            1,
            tol=0.015,
            max_steps=100,
            speed=self.carry_speed,
        )
        if slot:  # the object's box into the slot
            yield from self.insert(obj, self.scene.pos(target)[:2], rest + self.hang + 0.005, box=True)
        elif (
            site is not None and not inside
        ):  # onto a region (the cabinet top): its body, wherever it hangs now
            yield from self.insert(obj, xy - self.offset[:2], rest + self.hang + 0.005, box=False)
        else:
            yield from self.move("place", np.r_[xy, rest + self.hang + 0.015], 1, max_steps=50)
        yield from self.hold("release", -1)
        up = max(self.obs["robot0_eef_pos"][2] + 0.1, self.scene.box(self.scene.parent(target))[1][2] + 0.05)
        yield from self.move(
            "retract", np.r_[self.obs["robot0_eef_pos"][:2], up], -1, tol=0.015, max_steps=40
        )

    def insert(self, obj, goal, final_z, box, max_steps=80):
        """place closed-loop: steer the held object itself (its box centre, or its body) over `goal`, and
        go down only while it is within 4 mm of it. A grip that slipped in transit (a bowl held by the
        rim swings) or a narrow slot (a caddy compartment, a rack) needs this; a fixed eef target does not."""
        trail = []
        for _ in range(max_steps):
            lo, hi = self.scene.box(obj)
            err = goal - ((lo[:2] + hi[:2]) / 2 if box else self.scene.pos(obj)[:2])
            eef = self.obs["robot0_eef_pos"]
            aligned = np.linalg.norm(err) < 0.004
            trail = trail + [eef[2]] if aligned else []  # heights while going down
            if eef[2] < final_z + 0.005 or (len(trail) > 10 and trail[-10] - eef[2] < 0.003):
                return  # down, or resting on something
            a = self._action(np.r_[eef[:2] + 2 * err, eef[2] - (0.02 if aligned else 0.0)], 1)
            a[:3] *= 0.5
            self.obs = yield SKILL_ID["place"], a

    def _tallest_between(self, a, b, exclude):
        """Top of the tallest obstacle within 8 cm of the straight path a -> b in the table plane."""
        boxes = self.scene.obstacles(exclude)
        centres = (boxes[:, 0, :2] + boxes[:, 1, :2]) / 2
        d = b - a
        t = np.clip(((centres - a) @ d) / max(d @ d, 1e-9), 0, 1)
        dist = np.linalg.norm(centres - (a + t[:, None] * d), axis=1)
        near = dist < 0.08 + np.linalg.norm(boxes[:, 1, :2] - boxes[:, 0, :2], axis=1) / 2
        return float(boxes[near, 1, 2].max()) if near.any() else 0.0

    # ------------------------------------------------------------------ articulated objects
    def _joint(self, name):
        """(joint id, its world axis, qpos) of the joint a BDDL region or object refers to."""
        e = self.scene.e
        try:
            j = self.scene.joint(name)
        except ValueError as err:
            raise Unsupported(str(err)) from None
        return j, self.scene.d.xaxis[j].copy(), float(e.sim.data.qpos[e.sim.model.jnt_qposadr[j]])

    def drawer(self, region, opening):
        """open a drawer: grasp its handle from the front, fingers vertical, and pull; close one: push its
        front with the closed gripper. The handle is the drawer geom furthest out along the opening
        direction; the drawer slides 0.16 m (open below qpos -0.14, closed above -0.005)."""
        j, axis, q = self._joint(region)
        open_dir = -axis  # the cabinets open towards negative qpos
        geoms = [
            g
            for g in self.scene.geoms(self.scene.e.object_sites_dict[region].parent_name)
            if self.scene.m.geom_bodyid[g] == self.scene.m.jnt_bodyid[j]
        ]
        boxes = self.scene.boxes(geoms)
        centres = boxes.mean(1)  # (n, 3)
        handle = centres[int(np.argmax(centres @ open_dir))]
        if not opening:  # close: push the front back with the closed gripper, top-down (a side grasp of a
            # bottom drawer would put the hand into the table)
            self.set_yaw(wrap_yaw(np.arctan2(open_dir[1], open_dir[0])))  # fingers across the front
            # tilt the fingertips 35 degrees towards the push: the hand trails back and up, clear of the
            # drawer above and its handle
            tilt = np.cross([0.0, 0.0, -1.0], -open_dir)
            self.q_target = T.quat_multiply(
                T.axisangle2quat(tilt / np.linalg.norm(tilt) * np.radians(35)), self.q_target
            )
            front = handle + open_dir * 0.035
            yield from self.move(
                "approach", self.jitter(np.r_[front[:2], handle[2] + 0.12], 0.5), 1, tol=0.015
            )
            yield from self.move("approach", np.r_[front[:2], handle[2]], 1, tol=0.008)
            yield from self.move(
                "close",
                np.r_[front[:2] + open_dir[:2] * (q - 0.03), handle[2]],
                1,
                tol=0.01,
                max_steps=60,
                speed=0.5,
            )  # q < 0 while open: push in by |q| + 3 cm
            yield from self.move(
                "retract",
                self.obs["robot0_eef_pos"] + np.r_[open_dir[:2] * 0.05, 0.1],
                1,
                tol=0.02,
                max_steps=40,
            )
            return
        # open: gripper pointing into the drawer (z_g = -open_dir), fingers vertical (y_g = world z)
        z_g, y_g = -open_dir, np.array([0.0, 0.0, 1.0])
        self.q_target = T.mat2quat(np.stack([np.cross(y_g, z_g), y_g, z_g], axis=1))
        front = handle + open_dir * 0.12
        yield from self.move("approach", self.jitter(front + [0, 0, 0.05], 0.5), -1, tol=0.02)
        yield from self.move("approach", front, -1, tol=0.01)
        yield from self.move("grasp", handle + open_dir * 0.005, -1, tol=0.006, max_steps=40)
        yield from self.hold("grasp", 1)
        yield from self.move(
            "open", self.obs["robot0_eef_pos"] + open_dir * (q + 0.17), 1, tol=0.01, max_steps=60, speed=0.5
        )
        yield from self.hold("release", -1)
        yield from self.move(
            "retract", self.obs["robot0_eef_pos"] + open_dir * 0.08, -1, tol=0.015, max_steps=30
        )
        self.set_yaw(0.0)
        yield from self.move("retract", self.obs["robot0_eef_pos"] + [0, 0, 0.12], -1, tol=0.02, max_steps=40)

    def turn_on(self, fixture):
        """turn a stove knob: grasp its bar at the hinge, top-down, and twist the wrist ~1 rad."""
        j, axis, q = self._joint(fixture)
        body = self.scene.m.jnt_bodyid[j]
        hinge = self.scene.d.xpos[body].copy()
        boxes = self.scene.boxes(self.scene.body_geoms(body))
        hi = boxes[:, 1].max(0)
        long_yaw, _, _ = self.scene.footprint(
            boxes[boxes[:, 1, 2] > hi[2] - 0.02]
        )  # the bar on top of the knob
        grip_at = np.r_[hinge[:2], hi[2] - 0.02]
        yield from self.move("approach", self.jitter(grip_at + [0, 0, 0.08], 0.5), -1, yaw=wrap_yaw(long_yaw))
        yield from self.move("grasp", grip_at, -1, tol=0.006, max_steps=40)
        yield from self.hold("grasp", 1)
        yield from self.move("turn", grip_at, 1, yaw=self.yaw + np.sign(axis[2]) * 1.0, max_steps=40)
        yield from self.hold("release", -1)
        yield from self.move("retract", self.obs["robot0_eef_pos"] + [0, 0, 0.1], -1, tol=0.015, max_steps=40)

    def push(self, obj, region):
        """push a flat object (a plate) over the table until its body is at the region's centre."""
        goal = self.scene.pos(region)[:2]
        lo, hi = self.scene.box(obj)
        start = self.scene.pos(obj)[:2]
        u = (goal - start) / max(np.linalg.norm(goal - start), 1e-6)  # push direction
        radius = np.abs(u) @ ((hi[:2] - lo[:2]) / 2)  # extent of the object along u
        z = lo[2] + 0.022  # closed fingertips ~1 cm above the table, against the rim
        behind = start - u * (radius + 0.03)
        # the wrist yaw that keeps the hand off the neighbours (a cabinet behind the plate), and a
        # travel height above everything between here and there
        obstacles = self.scene.obstacles({obj})
        yaws = np.linspace(-np.pi / 2, np.pi / 2, 8, endpoint=False)
        self.set_yaw(min(yaws, key=lambda y: hand_cost(behind, y, z, obstacles) + 0.01 * abs(y)))
        eef = self.obs["robot0_eef_pos"]
        high = max(z + 0.08, self._tallest_between(eef[:2], behind, {obj}) + 0.06)
        yield from self.move("approach", self.jitter(np.r_[behind, high], 0.5), 1, tol=0.015)
        yield from self.move("approach", np.r_[behind, z], 1, tol=0.008)
        yield from self.move(
            "push", np.r_[goal - u * (radius + 0.015), z], 1, tol=0.01, max_steps=80, speed=0.5
        )
        yield from self.move(
            "retract", self.obs["robot0_eef_pos"] + np.r_[-0.05 * u, 0.1], 1, tol=0.02, max_steps=40
        )

    # ------------------------------------------------------------------ the plan
    def steps(self):
        """The goal's predicates as primitives, in an order that works: open first, close last."""
        e, plan = self.scene.e, []
        for g in self.goal:
            pred, args = g[0], g[1:]
            if pred in ("in", "on"):
                obj, target = args
                site = e.object_sites_dict.get(target)
                if (
                    pred == "in"
                    and site is not None
                    and getattr(site, "joints", None)
                    and not e.object_states_dict[target].is_open()
                ):
                    plan.append(
                        (0, "drawer", (target, True))
                    )  # "open the top drawer and put the bowl inside"
                if "push" in self.instruction:
                    plan.append((2, "push", (obj, target)))
                else:
                    plan.append((2, "pickplace", (obj, target, pred == "in")))
            elif pred in ("open", "close") and args[0] in e.object_sites_dict and "cabinet" in args[0]:
                plan.append((0 if pred == "open" else 3, "drawer", (args[0], pred == "open")))
            elif pred == "turnon":
                plan.append((1, "turn_on", args))
            else:
                raise Unsupported(f"goal ({' '.join(g)}) has no primitive yet")
            if pred in ("in", "on") and np.linalg.norm(self.scene.pos(args[0])[:2]) > 0.5:
                raise Unsupported(f"{args[0]} was placed out of reach at {self.scene.pos(args[0]).round(2)}")
        targets = [g[2] for g in self.goal if g[0] in ("in", "on")]
        self.slots = {
            (g[1], g[2]): (targets[:i].count(g[2]), targets.count(g[2]))
            for i, g in enumerate(g for g in self.goal if g[0] in ("in", "on"))
        }
        return [step for _, *step in sorted(plan, key=lambda s: s[0])]

    def plan(self, obs):
        """Generator of (skill id, action); `obs` is the raw observation after the settle steps."""
        self.obs = obs
        self.q_down = obs["robot0_eef_quat"].copy()  # the reset pose points the gripper down: keep it
        self.set_yaw(0.0)
        for kind, args in self.steps():
            if kind == "pickplace":
                obj, target, inside = args
                yield from self.pick(obj)
                yield from self.place(obj, target, inside)
            else:
                yield from getattr(self, kind)(*args)
