"""Putting an object down out of the way: ``PlaceAtPointExpert`` and ``free_spot`` (used to clear
an object out of a drawer's way before the drawer is opened, ``drawer.DrawerThenPlaceExpert``)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.sim.experts.geometry import aabb
from pipeline.sim.experts.goals import GoalPredicate, TargetInfo
from pipeline.sim.experts.pick_place import PickPlaceExpert
from pipeline.sim.experts.primitives import ExpertContext
from pipeline.sim.experts.scene import collision_geoms, geom_corners, obstacle_corners, robot_base, surface_height


class PlaceAtPointExpert(PickPlaceExpert):
    """Grasp ``obj`` and put it down on the surface at a point (xy): clears an object out of the
    way of a fixture that is about to move over it (``drawer.DrawerThenPlaceExpert``).  The
    caller's ``goal_check`` says when it is done."""

    def __init__(self, env, obj: str, point_xy: np.ndarray, ctx: ExpertContext, **kwargs) -> None:
        self.point_xy = np.asarray(point_xy, dtype=np.float64)[:2].copy()
        super().__init__(env, GoalPredicate("on", (obj, "surface point")), ctx, **kwargs)

    def _describe_target(self, env, pred: GoalPredicate) -> TargetInfo | None:
        return None

    def place_xy(self) -> np.ndarray:
        return self.point_xy + self._place_jitter[:2]


def free_spot(
    env, obj: str, keep_out: np.ndarray, *, margin: float = 0.03, keep_out_margin: float = 0.1
) -> np.ndarray | None:
    """A point (xy) on the surface ``obj`` stands on, near it, where its footprint (plus
    ``margin``) touches no other object or fixture and stays ``keep_out_margin`` clear of the
    ``keep_out`` corners (G, 8, 3; where a drawer will be once pulled out: the hand needs room
    around the object), within comfortable reach of the robot (0.35-0.70 m from its base).  The
    candidate with the least distance from the object plus half its distance from a 0.55 m
    reach, or None."""
    geoms = collision_geoms(env, obj)
    lo, hi = aabb(geom_corners(env, geoms))
    centre = (lo + hi) / 2
    radius = 0.5 * float(np.linalg.norm(hi[:2] - lo[:2])) + margin
    support = surface_height(env, centre[:2], lo[2] + 0.005, set(int(g) for g in geoms))
    blockers = [(c, radius) for c in obstacle_corners(env, exclude=[obj])]
    blockers += [(c, radius + keep_out_margin) for c in np.asarray(keep_out).reshape(-1, 8, 3)]
    b_lo = np.array([c.min(axis=0) for c, _ in blockers]).reshape(-1, 3)
    b_hi = np.array([c.max(axis=0) for c, _ in blockers]).reshape(-1, 3)
    b_r = np.array([r for _, r in blockers])
    base = robot_base(env)
    best: tuple[float, np.ndarray] | None = None
    for r in (0.10, 0.14, 0.18, 0.22, 0.26):
        for k in range(24):
            phi = 2 * math.pi * k / 24
            xy = centre[:2] + r * np.array([math.cos(phi), math.sin(phi)])
            reach = float(np.linalg.norm(xy - base[:2]))
            if not 0.35 <= reach <= 0.70:
                continue
            near = (b_lo[:, 0] < xy[0] + b_r) & (b_hi[:, 0] > xy[0] - b_r) & (b_lo[:, 1] < xy[1] + b_r) & (b_hi[:, 1] > xy[1] - b_r)
            if (near & (b_hi[:, 2] > lo[2] + 0.005)).any():
                continue
            here = surface_height(env, xy, hi[2] + 0.05, set())
            if support is None or here is None or abs(here - support) > 0.01:
                continue  # not the same surface (off the table, onto something)
            cost = r + 0.5 * abs(reach - 0.55)
            if best is None or cost < best[0]:
                best = (cost, xy)
    return None if best is None else best[1]
