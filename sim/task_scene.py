"""Privileged scene geometry for the scripted expert (sim/scripted_expert.py): boxes and a model of the Panda
hand.

The simulator knows where everything is; the expert reads it here instead of perceiving it:

    object / fixture name --obj_body_id--> body --subtree--> collision geoms --geom_aabb, xpos, xmat-->
        world boxes (n, 2, 3) [lo, hi]            what the hand must not hit, and what a grasp aims at
    BDDL site region (basket_1_contain_region) --> site pos +- |xmat| size     where an object must go

`hand_cost` scores a top-down gripper pose against those boxes; the expert picks the candidate grasp,
place point or wrist yaw with the lowest cost, so a neighbour, a basket wall or a cabinet above a
drawer changes how it moves. All positions are world coordinates in metres.
"""

import numpy as np


class Scene:
    """Privileged geometry: collision-geom boxes of objects and fixtures, and BDDL site regions."""

    def __init__(self, env):
        self.e = env.env  # the robosuite task env inside LIBERO's wrapper
        self.m, self.d = self.e.sim.model._model, self.e.sim.data._data  # raw mujoco structs
        self._geoms = {}

    def body_geoms(self, root):
        """Ids of the collision geoms of body `root` and every body below it."""
        m = self.m
        inside = np.zeros(m.nbody, bool)
        inside[root] = True
        for b in range(root + 1, m.nbody):  # mujoco stores parents before children
            inside[b] = inside[m.body_parentid[b]]
        return [
            g
            for g in range(m.ngeom)
            if inside[m.geom_bodyid[g]] and (m.geom_contype[g] or m.geom_conaffinity[g])
        ]  # visual geoms collide with nothing

    def joint(self, name):
        """The id of the one joint of a BDDL region's or fixture's object (drawer slide, knob hinge)."""
        obj = self.e.object_sites_dict.get(name) or self.e.get_object(name)
        joints = getattr(obj, "joints", None) or []
        if len(joints) != 1:
            raise ValueError(f"{name} has joints {joints}; expected exactly one")
        return self.e.sim.model.joint_name2id(joints[0])

    def geoms(self, name):
        """Collision geoms of an object or fixture."""
        if name not in self._geoms:
            self._geoms[name] = self.body_geoms(self.e.obj_body_id[name])
        return self._geoms[name]

    def boxes(self, geoms):
        """World axis-aligned boxes (n, 2, 3) [lo, hi] of the given geoms, from their local boxes."""
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])  # (8, 3)
        out = []
        for g in geoms:
            centre, half = self.m.geom_aabb[g, :3], self.m.geom_aabb[g, 3:]
            p = (signs * half + centre) @ self.d.geom_xmat[g].reshape(3, 3).T + self.d.geom_xpos[g]  # (8, 3)
            out.append((p.min(0), p.max(0)))
        return np.array(out).reshape(-1, 2, 3)

    def geom_boxes(self, name):
        return self.boxes(self.geoms(name))

    def box(self, name):
        """(lo, hi) world box of an object/fixture, or of a BDDL site region (e.g.
        basket_1_contain_region)."""
        if name in self.e.object_sites_dict:
            pos = self.e.sim.data.get_site_xpos(name)
            half = np.abs(self.e.sim.data.get_site_xmat(name)) @ np.asarray(
                self.e.object_sites_dict[name].size
            )
            return pos - half, pos + half
        b = self.geom_boxes(name)
        return b[:, 0].min(0), b[:, 1].max(0)

    def parent(self, name):
        """The object or fixture a BDDL site region belongs to (basket_1_contain_region -> basket_1)."""
        site = self.e.object_sites_dict.get(name)
        return site.parent_name if site is not None and site.parent_name in self.e.obj_body_id else name

    def pos(self, name):
        """Body (or site) position: what the BDDL predicates test against (On: xy within 3 cm)."""
        if name in self.e.object_sites_dict:
            return self.e.sim.data.get_site_xpos(name).copy()
        return self.d.xpos[self.e.obj_body_id[name]].copy()

    @staticmethod
    def footprint(boxes):
        """(yaw of the long horizontal axis, narrow width, long width) of boxes (n, 2, 3): PCA of their
        corners."""
        b = boxes
        xy = np.concatenate(
            [b[:, 0, :2], b[:, 1, :2], np.c_[b[:, 0, 0], b[:, 1, 1]], np.c_[b[:, 1, 0], b[:, 0, 1]]]
        )
        xy = xy - xy.mean(0)
        _, vecs = np.linalg.eigh(xy.T @ xy)  # ascending: vecs[:, 1] is the long axis
        return np.arctan2(vecs[1, 1], vecs[0, 1]), np.ptp(xy @ vecs[:, 0]), np.ptp(xy @ vecs[:, 1])

    def obstacles(self, exclude):
        """Geom boxes (n, 2, 3) of every object and fixture whose name is not in `exclude`."""
        names = [n for n in (*self.e.objects_dict, *self.e.fixtures_dict) if n not in exclude]
        return np.concatenate([np.zeros((0, 2, 3))] + [self.geom_boxes(n) for n in names])


def wrap_yaw(yaw):
    """The parallel gripper is symmetric under a half turn: map a yaw into [-pi/2, pi/2)."""
    return (yaw + np.pi / 2) % np.pi - np.pi / 2


def hand_cost(xy, yaw, z, obstacles):
    """How deep obstacle boxes reach into the open hand and fingertips with the eef at (xy, z), `yaw`.

    The Panda hand is a ~0.21 x 0.065 m block from ~3 cm above the eef point; the open fingertips sit
    4.5 cm either side along the finger axis and ~1 cm below it (measured on the robosuite model).
    Overlap is tested with separating axes in the table plane; the cost sums penetration heights.
    """
    along = np.array([-np.sin(yaw), np.cos(yaw)])  # finger axis: the eef y axis, world y at yaw 0
    across = np.array([np.cos(yaw), np.sin(yaw)])
    lo, hi = obstacles[:, 0], obstacles[:, 1]  # (n, 3)
    box = np.stack(
        [lo[:, :2], np.c_[hi[:, 0], lo[:, 1]], np.c_[lo[:, 0], hi[:, 1]], hi[:, :2]], 1
    )  # (n, 4, 2)
    parts = [(xy, 0.11, 0.038, z + 0.028)] + [
        (xy + k * 0.045 * along, 0.015, 0.015, z - 0.012) for k in (-1, 1)
    ]
    cost = 0.0
    for centre, half_along, half_across, bottom in parts:
        rect = np.array(
            [centre + i * half_along * along + j * half_across * across for i in (-1, 1) for j in (-1, 1)]
        )
        hit = hi[:, 2] > bottom
        for axis in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), along, across):
            pb, pr = box @ axis, rect @ axis  # (n, 4), (4,)
            hit &= (pb.max(1) > pr.min()) & (pr.max() > pb.min(1))
        cost += float(np.sum((hi[:, 2] - bottom)[hit]))
    return cost
