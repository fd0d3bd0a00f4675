"""The pick-and-place expert: ``(On obj target)`` / ``(In obj region)`` for a movable object.

Plan, re-evaluated from the sim every step (closed loop):
1. Grasp choice (``plan_grasp``): top-down, at the object's centre for solid objects, on the rim
   for hollow ones (bowls, mugs: the fingers straddle the wall), on the thinnest part for objects
   too wide for the hand (a pan's handle).  The yaw is the candidate with the least overlap
   between the hand (two fingers; the palm ~3 cm above the grip point spanning ~+-10 cm along the
   finger axis) and the neighbouring objects and fixtures.
2. Approach above the grasp point, descend decelerating, close the gripper over several steps,
   lift; if the object did not rise with the hand, open and re-grasp.
3. Transport at a height that clears everything between here and the target, lower until the
   object's bottom is just above the support (ray cast) under the place point, release (for rim
   grasps the hand moves toward the object's centre while opening), retreat.
4. If the goal does not hold after release, grasp and place again (``ScriptedExpert`` restarts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import mujoco
import numpy as np

from pipeline.sim.experts import register_expert
from pipeline.sim.experts.goals import GoalPredicate, TargetInfo, describe_target
from pipeline.sim.experts.primitives import (
    GRIPPER_CLOSE,
    GRIPPER_OPEN,
    MAX_GRIPPER_WIDTH,
    ExpertContext,
    Pose,
    ScriptedExpert,
    aabb,
    body_pos,
    box_overlap,
    collision_geoms,
    current_yaw,
    geom_corners,
    hold,
    move_to,
    nearest_equivalent_yaw,
    obstacle_corners,
    retreat,
    set_gripper,
    site_pos,
    site_rot,
    rotz,
    top_down_rotation,
    width_along,
    yaw_of_finger_axis,
)

#: Hand geometry relative to the grip site (measured on LIBERO's Panda): fingertips ~1 cm below
#: it, the palm from ~3 cm above it, spanning ~+-10 cm along the finger axis and ~+-3 cm across.
FINGER_HALF = 0.012
PALM_HALF_U, PALM_HALF_V = 0.105, 0.035
PALM_Z_LO, PALM_Z_HI = 0.035, 0.16
FINGER_Z_LO = -0.013
#: Rim grasps prefer a grip point at this horizontal distance (m) from the robot's base: the
#: arm reaches down steeply there (near the base it cannot, far away it runs out of reach).
COMFORT_REACH = 0.6
REACH_COST = 3.0
#: Largest object width the open fingers close around comfortably.
GRASPABLE_WIDTH = 0.068


@dataclass
class GraspPlan:
    pos: np.ndarray  #: grip-site target (3,)
    yaw: float
    rim: bool  #: grasped on a rim (release moves toward the centre)
    centre: np.ndarray  #: object centre (3,), for release
    phi: float = 0.0  #: rim grasps: direction from the centre to the grasped wall
    radius: float = 0.0  #: rim grasps: wall radius
    depth: float = 0.0  #: solid grasps: grip point below the object's top
    cost: float = 0.0  #: planning cost (collision overlap * 1e5 + preferences)
    about_origin: bool = False  #: rim planned around the body origin (a handle skews the bounds)


def rim_top(corners: np.ndarray, centre: np.ndarray, phi: float, radius: float) -> float:
    """Height of a hollow object's wall top in direction ``phi`` (it may be tilted)."""
    pc = corners.mean(axis=1)
    rel = pc[:, :2] - centre[:2]
    ang = np.arctan2(rel[:, 1], rel[:, 0])
    dang = np.abs((ang - phi + np.pi) % (2 * np.pi) - np.pi)
    near = (dang < 0.45) & (np.linalg.norm(rel, axis=1) > 0.5 * radius)
    tops = corners[..., 2].max(axis=1)
    return float(tops[near].max()) if near.any() else float(tops.max())


def _candidate_cost(obstacles, grip: np.ndarray, u: np.ndarray, opening: float) -> float:
    """Overlap volume of the hand at a grasp with the obstacles (fingers and palm)."""
    cost = 0.0
    for side in (-1.0, 1.0):
        tip = grip + side * u * (opening / 2 + FINGER_HALF)
        cost += box_overlap(obstacles, tip, u, FINGER_HALF, FINGER_HALF * 1.5, grip[2] + FINGER_Z_LO, grip[2] + PALM_Z_LO)
    cost += box_overlap(obstacles, grip, u, PALM_HALF_U, PALM_HALF_V, grip[2] + PALM_Z_LO, grip[2] + PALM_Z_HI)
    return cost


def footprint_widths(corners: np.ndarray, n_angles: int) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal extents of ``corners`` along ``n_angles`` directions evenly spread over [0, pi)."""
    angles = np.linspace(0, math.pi, n_angles, endpoint=False)
    widths = np.array([width_along(corners, np.array([math.cos(a), math.sin(a), 0.0])) for a in angles])
    return angles, widths


def surface_height(env, xy: np.ndarray, z_from: float, exclude_geoms: set[int]) -> float | None:
    """Height of the first surface below (xy, z_from), ignoring the robot and ``exclude_geoms``."""
    model, data = env.sim.model._model, env.sim.data._data
    pnt = np.array([xy[0], xy[1], z_from], dtype=np.float64)
    vec = np.array([0.0, 0.0, -1.0])
    geomid = np.zeros(1, dtype=np.int32)
    for _ in range(12):
        dist = mujoco.mj_ray(model, data, pnt, vec, None, 1, -1, geomid)
        if dist < 0:
            return None
        g = int(geomid[0])
        hit = pnt + vec * dist
        body = model.body(int(model.geom_bodyid[g])).name
        if g in exclude_geoms or body.startswith(("robot", "gripper")) or (
            model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0
        ):
            pnt = hit + vec * 1e-4
            continue
        return float(hit[2])
    return None


class PickPlaceExpert(ScriptedExpert):
    #: attempts at grasp-and-place before giving up
    max_attempts = 5

    def __init__(self, env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> None:
        super().__init__(env, ctx.rng, ctx.cfg, ctx=ctx, **kwargs)
        self.pred = pred
        self.obj = pred.subject
        self.target: TargetInfo = describe_target(env, pred.target)
        self.obj_geoms = collision_geoms(env, self.obj)
        self._obj_geom_set = set(int(g) for g in self.obj_geoms)
        self.plan: GraspPlan | None = None
        self._finger_geoms = self._gripper_geoms()
        self._place_jitter = ctx.jitter_xy()
        #: yaws (solid) / rim directions (hollow) of grasps that failed, avoided on the next try
        self._failed_yaws: list[float] = []
        #: the held object has been lowered to its release height (``post_ready``)
        self._lowered = False

    # ------------------------------------------------------------------ state
    def _gripper_geoms(self) -> set[int]:
        model = self.env.sim.model
        return {
            g
            for g in range(model.ngeom)
            if (model.body_id2name(int(model.geom_bodyid[g])) or "").startswith("gripper0_")
        }

    def obj_corners(self) -> np.ndarray:
        return geom_corners(self.env, self.obj_geoms)

    def obj_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return aabb(self.obj_corners())

    def touching(self) -> tuple[bool, bool]:
        """Whether the left / right finger touches the object."""
        data, model = self.env.sim.data, self.env.sim.model
        left = right = False
        for i in range(data.ncon):
            c = data.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            for a, b in ((g1, g2), (g2, g1)):
                if a in self._finger_geoms and b in self._obj_geom_set:
                    name = model.body_id2name(int(model.geom_bodyid[a])) or ""
                    if "left" in name or "joint1" in name:
                        left = True
                    else:
                        right = True
        return left, right

    def holding(self) -> bool:
        st = self.ctx.state()
        left, right = self.touching()
        return self.ctx.gripper > 0 and st.gripper_width > 0.004 and (left or right) and (left and right or st.gripper_width < 0.07)

    # ------------------------------------------------------------------ grasp planning
    def robot_base(self) -> np.ndarray:
        try:
            return body_pos(self.env, "robot0_base")
        except Exception:  # another robot naming: the base stands at -x of the table centre
            return np.array([-0.66, 0.0, 0.9])

    def plan_grasp(self) -> GraspPlan:
        corners = self.obj_corners()
        lo, hi = aabb(corners)
        centre = (lo + hi) / 2
        height = hi[2] - lo[2]
        obstacles = obstacle_corners(self.env, exclude=[self.obj])
        cur = current_yaw(self.ctx.state().ee_rot)
        bad = self._failed_yaws
        surface = surface_height(self.env, centre[:2], hi[2] + 0.05, set())
        hollow = (
            surface is not None
            and height > 0.025
            and hi[2] - surface > 0.55 * height
            and min(hi[0] - lo[0], hi[1] - lo[1]) > 0.05
        )
        best: tuple[float, GraspPlan] | None = None
        wide = max(hi[0] - lo[0], hi[1] - lo[1]) > 0.16
        if hollow and wide:
            # too wide for a bowl-like rim grasp (a pan): take its handle if the hand fits there
            plan = self._thin_part_grasp(corners, obstacles, cur)
            if plan is not None and plan.cost < 1.0:
                return plan
        if hollow:
            # rim: pieces whose top is near the top of the body; wall radius from their centres
            tops = corners[..., 2].max(axis=1)
            if wide:  # centre on the body's origin (a handle skews the bounding box)
                origin = body_pos(self.env, self.obj)
                centre = np.array([origin[0], origin[1], centre[2]])
                near = np.linalg.norm(corners.mean(axis=1)[:, :2] - centre[:2], axis=1) < 0.13
                rim_pieces = corners[near & (tops > tops[near].max() - 0.015)]
            else:
                rim_pieces = corners[tops > hi[2] - 0.015]
            piece_centres = rim_pieces.mean(axis=1)
            radii = np.linalg.norm(piece_centres[:, :2] - centre[:2], axis=1)
            radius = float(np.median(radii)) if len(radii) else 0.5 * min(hi[0] - lo[0], hi[1] - lo[1]) - 0.01
            # the object's own parts outside the wall (a mug's handle) are obstacles for the fingers
            all_centres = corners.mean(axis=1)
            outside = np.linalg.norm(all_centres[:, :2] - centre[:2], axis=1) > radius + 0.015
            rim_obstacles = np.concatenate([obstacles, corners[outside]]) if outside.any() else obstacles
            base = self.robot_base()
            for k in range(16):
                phi = 2 * math.pi * k / 16
                d = np.array([math.cos(phi), math.sin(phi), 0.0])
                z = rim_top(corners, centre, phi, radius) - 0.012
                grip = np.array([centre[0], centre[1], z]) + d * radius
                cost = _candidate_cost(rim_obstacles, grip, d, 0.05) * 1e5
                # prefer a grip point at a comfortable reach from the robot's base (the side
                # facing the robot for most objects, the far side for one close to the base,
                # where the hand cannot come down steeply) and a small turn from now
                cost += REACH_COST * abs(float(np.linalg.norm(grip[:2] - base[:2])) - COMFORT_REACH)
                yaw = nearest_equivalent_yaw(yaw_of_finger_axis(d), cur)
                cost += 0.05 * abs(yaw - cur)
                cost += sum(1.0 for b in bad if abs(math.remainder(phi - b, 2 * math.pi)) < 0.5)
                if best is None or cost < best[0]:
                    best = (cost, GraspPlan(grip, yaw, True, centre, phi=phi, radius=radius, about_origin=wide))
            assert best is not None
            return best[1]
        depth = float(np.clip(0.5 * height, 0.008, 0.03))
        grip_centre = np.array([centre[0], centre[1], hi[2] - depth])
        for k in range(18):
            yaw = math.pi * k / 18 - math.pi / 2
            u = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
            width = width_along(corners, u)
            cost = _candidate_cost(obstacles, grip_centre, u, min(MAX_GRIPPER_WIDTH, width + 0.02)) * 1e5
            cost += max(0.0, width - GRASPABLE_WIDTH) * 100 + 0.5 * width
            yaw_c = nearest_equivalent_yaw(yaw, cur)
            cost += 0.02 * abs(yaw_c - cur)
            cost += sum(1.0 for b in bad if abs(math.remainder(yaw - b, math.pi)) < 0.3)
            if best is None or cost < best[0]:
                best = (cost, GraspPlan(grip_centre, yaw_c, False, centre, depth=depth))
        assert best is not None
        plan = best[1]
        u = np.array([-math.sin(plan.yaw), math.cos(plan.yaw), 0.0])
        if width_along(corners, u) > GRASPABLE_WIDTH:
            plan = self._thin_part_grasp(corners, obstacles, cur) or plan
        return plan

    def _thin_part_grasp(self, corners, obstacles, cur: float) -> GraspPlan | None:
        """For objects wider than the hand: grasp the longest thin piece that sticks out of the
        bulk (a pan's handle), a little toward the bulk from the piece's middle."""
        lo, hi = aabb(corners)
        centre = (lo + hi) / 2
        origin = body_pos(self.env, self.obj)
        best = None
        for piece in corners:
            plo, phi_ = aabb(piece)
            pc = (plo + phi_) / 2
            for k in range(12):
                yaw = math.pi * k / 12 - math.pi / 2
                u = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
                width = width_along(piece, u)
                length = width_along(piece, np.array([-u[1], u[0], 0.0]))
                if width > GRASPABLE_WIDTH - 0.015 or length < 0.05:
                    continue
                along = np.array([-u[1], u[0], 0.0])
                if (origin - pc)[:2] @ along[:2] < 0:
                    along = -along
                xy = pc[:2] + along[:2] * 0.2 * length
                grip = np.array([xy[0], xy[1], phi_[2] - float(np.clip(0.5 * (phi_[2] - plo[2]), 0.008, 0.02))])
                cost = _candidate_cost(obstacles, grip, u, width + 0.03) * 1e5
                # prefer long pieces far from the bulk (handles), then a small turn
                cost -= 1.0 * float(np.linalg.norm(pc[:2] - origin[:2])) + 0.5 * length
                yaw_c = nearest_equivalent_yaw(yaw, cur)
                cost += 0.02 * abs(yaw_c - cur)
                if best is None or cost < best[0]:
                    overlap = _candidate_cost(obstacles, grip, u, width + 0.03) * 1e5
                    best = (cost, GraspPlan(grip, yaw_c, False, centre, cost=overlap))
        return None if best is None else best[1]

    # ------------------------------------------------------------------ place planning
    def _under_point(self) -> np.ndarray | None:
        """For ``(On obj site)``: a point where LIBERO's ``under`` test wants the object's origin:
        a few cm above the site's top face along the site's own z axis (some regions, like a wine
        rack's slots, are tilted)."""
        t = self.target
        if t.kind != "site" or self.pred.name != "on" or t.half_size is None:
            return None
        rot = site_rot(self.env, t.name)
        # LIBERO evaluates ``rot @ (p - site)``, so the valid set is ``site + rot^T q``
        return site_pos(self.env, t.name) + rot.T @ np.array([0.0, 0.0, t.half_size[2] + 0.03])

    def place_xy(self) -> np.ndarray:
        t = self.target
        under = self._under_point()
        if under is not None:
            p = under
        elif t.kind == "site":
            p = site_pos(self.env, t.name)
        else:
            p = body_pos(self.env, t.name)
        return p[:2] + self._place_jitter[:2]

    def place_bottom_z(self, xy: np.ndarray, from_z: float) -> float:
        """Height at which the object's bottom should be released over ``xy``."""
        support = surface_height(self.env, xy, from_z, self._obj_geom_set)
        if support is None:
            support = 0.9
        z = support + 0.012
        under = self._under_point()
        if under is not None:
            origin_above_bottom = body_pos(self.env, self.obj)[2] - self.obj_bounds()[0][2]
            z = max(z, under[2] - origin_above_bottom)
        return z

    def _narrow_region_half(self) -> np.ndarray | None:
        """World half extent (LIBERO's own) of the ``In`` site region the object goes into; None
        for any other target."""
        t = self.target
        if t.kind != "site" or self.pred.name != "in" or t.half_size is None:
            return None
        return np.abs(site_rot(self.env, t.name) @ t.half_size)

    def _yaw_onto_narrow_axis(self, half: np.ndarray, n_angles: int) -> float:
        """Yaw (rad, resolution pi / ``n_angles``) that turns the held object's thinnest horizontal
        direction onto the narrow axis of a region of world half extent ``half``."""
        angles, widths = footprint_widths(self.obj_corners(), n_angles)
        thin = float(angles[int(np.argmin(widths))])
        narrow_axis = 0.0 if half[0] < half[1] else math.pi / 2
        return math.remainder(narrow_axis - thin, math.pi)

    def fit_yaw_change(self) -> float:
        """Yaw turn (rad) of the held object that fits its footprint into a narrow ``In`` region
        (a book into a caddy compartment); 0 when it fits as it is or the target is not a region."""
        half = self._narrow_region_half()
        if half is None:
            return 0.0
        corners = self.obj_corners()
        w_x = width_along(corners, np.array([1.0, 0.0, 0.0]))
        w_y = width_along(corners, np.array([0.0, 1.0, 0.0]))
        if w_x < 2 * half[0] and w_y < 2 * half[1]:
            return 0.0
        return self._yaw_onto_narrow_axis(half, 36)

    def fit_yaw_error(self) -> float:
        """Remaining yaw (rad, 1 degree resolution) that turns the held object's thinnest
        horizontal direction onto the narrow axis of an ``In`` region (0 for other targets);
        re-read every step while the object is carried and lowered (it can turn in the hand)."""
        half = self._narrow_region_half()
        return 0.0 if half is None else self._yaw_onto_narrow_axis(half, 180)

    def fit_clearance(self) -> float:
        """Smallest gap (m) per side between the aligned object's footprint and a narrow ``In``
        region (its world extent), used to keep the place jitter inside it."""
        half = np.sort(self._narrow_region_half()[:2])
        _, widths = footprint_widths(self.obj_corners(), 90)
        k = int(np.argmin(widths))
        thin, long_ = float(widths[k]), float(widths[(k + 45) % 90])
        return float(max(0.0, min(half[0] - thin / 2, half[1] - long_ / 2)))

    def clear_height(self, start_xy: np.ndarray, goal_xy: np.ndarray, margin: float) -> float:
        """Highest obstacle top in the corridor between two points (xy) of half-width ``margin``."""
        obstacles = obstacle_corners(self.env, exclude=[self.obj])
        if len(obstacles) == 0:
            return 0.9
        seg = goal_xy - start_xy
        length = float(np.linalg.norm(seg))
        u = seg / length if length > 1e-6 else np.array([1.0, 0.0])
        mid = (start_xy + goal_xy) / 2
        rel = obstacles[..., :2] - mid
        v = np.array([-u[1], u[0]])
        cu, cv = rel @ u, rel @ v
        inside = (cu.max(1) > -length / 2 - margin) & (cu.min(1) < length / 2 + margin) & (cv.max(1) > -margin) & (cv.min(1) < margin)
        if not inside.any():
            return 0.9
        return float(obstacles[inside][..., 2].max())

    # ------------------------------------------------------------------ the script
    def script(self) -> Iterator[np.ndarray]:
        for _ in range(self.max_attempts):
            if not self.holding():
                grasped = yield from self.grasp()
                if not grasped:
                    continue
            yield from self.transport_and_place()
            # let the object settle; the base class notices success
            yield from hold(self.ctx, 4)

    def grasp(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        if ctx.gripper > GRIPPER_OPEN or ctx.state().gripper_width < 0.06:
            yield from set_gripper(ctx, close=False, n=3, settle=6)
        st = ctx.state()
        lo, hi = self.obj_bounds()
        # rise first if the hand is low near the object (after a failed grasp or a release)
        if st.ee_pos[2] < hi[2] + 0.04:
            yield from move_to(ctx, Pose(st.ee_pos + np.array([0, 0, hi[2] + 0.06 - st.ee_pos[2]]), st.ee_rot), GRIPPER_OPEN, tol=0.015, max_steps=20)
        self.plan = self.plan_grasp()
        jitter = ctx.jitter_xy()
        hover = 0.05 + 0.02 * ctx.rng.random()

        def above() -> Pose:
            plan = self.plan_grasp_tracked()
            return Pose(plan.pos + jitter + np.array([0, 0, hover]), top_down_rotation(plan.yaw))

        def at() -> Pose:
            plan = self.plan_grasp_tracked()
            return Pose(plan.pos + jitter, top_down_rotation(plan.yaw))

        yield from move_to(ctx, above, GRIPPER_OPEN, tol=0.02, rot_tol=0.2, max_steps=60)
        reached = yield from move_to(ctx, at, GRIPPER_OPEN, tol=0.006, rot_tol=0.1, max_steps=50, max_speed=0.6)
        if not reached and float(np.linalg.norm(at().pos - ctx.state().ee_pos)) > 0.012:
            self._note_failed_grasp()  # blocked on the way down (a finger on the object or a neighbour)
            return False
        yield from hold(ctx, 2, at)
        yield from set_gripper(ctx, close=True, n=5, target=at)
        if ctx.state().gripper_width < 0.004:
            self._note_failed_grasp()
            return False  # closed on nothing
        # lift a little and check the object came along
        z0 = self.obj_bounds()[0][2]
        st = ctx.state()
        lift_target = Pose(st.ee_pos + np.array([0, 0, 0.06]), st.ee_rot)
        yield from move_to(ctx, lift_target, GRIPPER_CLOSE, tol=0.01, max_steps=15, max_speed=0.4)
        rose = self.obj_bounds()[0][2] - z0
        if rose < 0.025 or not self.holding():
            self._note_failed_grasp()
            yield from set_gripper(ctx, close=False, n=3, settle=6)
            return False
        return True

    def _note_failed_grasp(self) -> None:
        if self.plan is not None:
            self._failed_yaws.append(self.plan.phi if self.plan.rim else self.plan.yaw)

    def plan_grasp_tracked(self) -> GraspPlan:
        """The grasp plan moved with the object (it may settle, tilt or be nudged while the hand
        approaches): same yaw and grasp side, grip point recomputed from the current geometry."""
        plan = self.plan
        assert plan is not None
        corners = self.obj_corners()
        lo, hi = aabb(corners)
        centre = (lo + hi) / 2
        if plan.rim:
            if plan.about_origin:  # wide object: keep tracking the body origin
                origin = body_pos(self.env, self.obj)
                centre = np.array([origin[0], origin[1], centre[2]])
            d = np.array([math.cos(plan.phi), math.sin(plan.phi), 0.0])
            z = rim_top(corners, centre, plan.phi, plan.radius) - 0.012
            pos = np.array([centre[0], centre[1], z]) + d * plan.radius
        else:
            shift = centre - plan.centre
            pos = plan.pos + shift
            if plan.depth > 0:
                pos[2] = hi[2] - plan.depth
        return GraspPlan(pos, plan.yaw, plan.rim, centre, plan.phi, plan.radius, plan.depth, plan.cost, plan.about_origin)

    def transport_and_place(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        lo, hi = self.obj_bounds()
        fit = abs(self.fit_yaw_change()) > 1e-6  # a narrow region the object must be turned into
        rot0 = ctx.state().ee_rot
        descend_speed = 0.7
        if fit:
            # closed loop on the object's own yaw (it may turn in the hand), a place jitter kept
            # well inside the clearance, and a slower insertion
            c = self.fit_clearance()
            self._place_jitter = np.clip(self._place_jitter, -0.3 * c, 0.3 * c)
            descend_speed = 0.35

        def rot_now() -> np.ndarray:
            if not fit:
                return rot0
            return rotz(self.fit_yaw_error()) @ ctx.state().ee_rot

        radius = 0.5 * float(max(hi[0] - lo[0], hi[1] - lo[1]))

        def offset() -> float:  # grip site above the object's bottom
            return float(ctx.state().ee_pos[2] - self.obj_bounds()[0][2])

        start_xy = ctx.state().ee_pos[:2].copy()
        goal_obj_xy = self.place_xy()
        # grip site offset from the object's centre (xy) so that the object lands on the target
        def ref_xy() -> np.ndarray:
            # LIBERO's predicates test the object's body origin, not its bounding box; into a
            # narrow region, though, the walls constrain the footprint: centre that (the origin
            # of a book lies off its middle) and the origin stays inside with the footprint
            if fit:
                blo, bhi = self.obj_bounds()
                return (blo[:2] + bhi[:2]) / 2
            return body_pos(self.env, self.obj)[:2]

        def hand_xy() -> np.ndarray:
            return self.place_xy() + (ctx.state().ee_pos[:2] - ref_xy())

        carry_bottom = max(self.clear_height(start_xy, goal_obj_xy, radius + 0.04), self.place_bottom_z(goal_obj_xy, 1.6)) + 0.05
        carry_bottom = min(carry_bottom, 1.35)

        def up() -> Pose:
            st = ctx.state()
            return Pose(np.array([st.ee_pos[0], st.ee_pos[1], carry_bottom + offset()]), rot_now())

        def over() -> Pose:
            xy = hand_xy()
            return Pose(np.array([xy[0], xy[1], carry_bottom + offset()]), rot_now())

        grip_offset: list[np.ndarray] = []

        def down() -> Pose:
            # the hand-object offset is taken once the descent starts and may then change by at
            # most ~1 cm: when the object catches on something (a compartment wall) and pivots in
            # the hand, re-reading it every step makes the hand chase the object's origin away
            now = ctx.state().ee_pos[:2] - ref_xy()
            if not grip_offset:
                grip_offset.append(now)
            off = grip_offset[0] + np.clip(now - grip_offset[0], -0.01, 0.01)
            xy = self.place_xy() + off
            bottom = self.place_bottom_z(self.place_xy(), carry_bottom - 0.005)
            z = bottom + offset()
            if fit and abs(self.fit_yaw_error()) > 0.06:  # not aligned yet: do not go lower
                z = max(z, ctx.state().ee_pos[2])
            return Pose(np.array([xy[0], xy[1], z]), rot_now())

        self._lowered = False
        if ctx.state().ee_pos[2] < carry_bottom + offset() - 0.02:
            yield from move_to(ctx, up, GRIPPER_CLOSE, tol=0.02, max_steps=40)
        yield from move_to(ctx, over, GRIPPER_CLOSE, tol=0.012, rot_tol=0.05 if fit else 0.08, max_steps=80)
        yield from move_to(ctx, down, GRIPPER_CLOSE, tol=0.008, max_steps=50 if not fit else 80, max_speed=descend_speed)
        self._lowered = True
        if not self.holding():
            return
        yield from hold(ctx, 2)
        yield from self.release()

    def release(self) -> Iterator[np.ndarray]:
        """Open the hand where it is, free the fingers if the object clings to them, retreat up.

        (Rim grasps used to move toward the object's centre while opening; the fingers release
        only a few steps after the label flips, so that dragged a bowl ~2 cm off its place.)"""
        ctx = self.ctx
        st = ctx.state()
        target = Pose(st.ee_pos.copy(), st.ee_rot)
        yield from set_gripper(ctx, close=False, n=4, target=target, settle=12)
        yield from self.free_fingers()
        yield from retreat(ctx, dz=0.07 + 0.02 * ctx.rng.random(), max_steps=20)

    def free_fingers(self, tries: int = 3) -> Iterator[np.ndarray]:
        """After opening: make sure the object stays behind when the hand rises.

        A finger pad can stay pressed against the object after opening (or hook under an
        overhang, such as a milk carton's gable roof), and then friction carries the object up
        with the open hand and drops it outside the target.  While a finger still touches the
        object, centre the open fingers on it along the finger axis; then lift a little and, if
        the object came along, go back down and centre again."""
        ctx = self.ctx
        for _ in range(tries):
            if any(self.touching()):
                # a pad's top edge can sit under an overhang (the object hangs on it): lower the
                # open hand until the object rests on its support and the hand slides down past it
                # (fingertips stay above the object's bottom), then centre the fingers on it
                yield from self._slide_down()
                yield from self._centre_fingers()
            z0 = self.obj_bounds()[0][2]
            st = ctx.state()
            up = Pose(st.ee_pos + np.array([0.0, 0.0, 0.025]), st.ee_rot)
            yield from move_to(ctx, up, GRIPPER_OPEN, tol=0.006, max_steps=10, max_speed=0.3)
            if self.obj_bounds()[0][2] - z0 < 0.008 and not any(self.touching()):
                return
            # the object rose with the hand (or still touches it): back down and centre again
            st = ctx.state()
            down = Pose(st.ee_pos - np.array([0.0, 0.0, 0.02]), st.ee_rot)
            yield from move_to(ctx, down, GRIPPER_OPEN, tol=0.006, max_steps=8, max_speed=0.3)

    def _slide_down(self, slip: float = 0.006, max_steps: int = 14) -> Iterator[np.ndarray]:
        ctx = self.ctx
        st = ctx.state()
        rot = st.ee_rot
        gap0 = st.ee_pos[2] - self.obj_bounds()[0][2]
        for _ in range(max_steps):
            st = ctx.state()
            bottom = self.obj_bounds()[0][2]
            gap = st.ee_pos[2] - bottom
            if gap0 - gap > slip or st.ee_pos[2] + FINGER_Z_LO < bottom + 0.01:
                return
            target = Pose(np.array([st.ee_pos[0], st.ee_pos[1], st.ee_pos[2] - 0.01]), rot)
            yield ctx.action_to(target, GRIPPER_OPEN, max_speed=0.25)

    def _centre_fingers(self) -> Iterator[np.ndarray]:
        ctx = self.ctx
        st = ctx.state()
        u = st.ee_rot[:, 0].copy()
        u[2] = 0.0
        n = float(np.linalg.norm(u))
        if n < 1e-6:
            return
        u /= n
        # the object's extent along the finger axis at the pads' height
        corners = self.obj_corners()
        z = st.ee_pos[2]
        near = (corners[..., 2].min(axis=1) < z + 0.03) & (corners[..., 2].max(axis=1) > z - 0.015)
        pts = corners[near] if near.any() else corners
        proj = pts[..., :2].reshape(-1, 2) @ u[:2]
        mid = 0.5 * (float(proj.max()) + float(proj.min()))
        shift = mid - float(st.ee_pos[:2] @ u[:2])
        target = Pose(st.ee_pos + u * shift, st.ee_rot)

        yield from move_to(ctx, target, GRIPPER_OPEN, tol=0.003, max_steps=8, max_speed=0.2)

    def post_ready(self) -> bool:
        # the goal region is often entered on the way down (a basket, a bowl): finish lowering
        # before releasing, a tall object dropped from there tips over
        return self._lowered or not self.holding()

    def post_success_script(self) -> Iterator[np.ndarray]:
        if self.ctx.gripper > GRIPPER_OPEN or self.holding():
            yield from self.release()
        else:
            yield from retreat(self.ctx, dz=0.05, max_steps=15)
        while True:
            yield self.ctx.action_to(self.ctx.hold_pose(), GRIPPER_OPEN)


def _claims(env, pred: GoalPredicate) -> bool:
    """A movable object to be put on/in something (objects, fixtures or regions)."""
    if pred.name not in ("on", "in") or pred.target is None:
        return False
    inner = env.raw.env
    return pred.subject in inner.objects_dict and (
        pred.target in inner.objects_dict or pred.target in inner.fixtures_dict or pred.target in inner.object_sites_dict
    )


@register_expert("pick_place", claims=_claims, priority=0)
def build_pick_place(env, pred: GoalPredicate, ctx: ExpertContext, **kwargs) -> PickPlaceExpert:
    return PickPlaceExpert(env, pred, ctx, **kwargs)
