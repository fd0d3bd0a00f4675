"""Where LIBERO's own goal test accepts an object, for each On / In goal on a site region.

    .venv/bin/python benchmarks/goal_region_scan.py --suite libero_90 --task 86 --task 89 --task 77

For every ``(On obj site)`` / ``(In obj site)`` goal predicate of a task (init state 0), scans a
grid of object-origin positions around the site with the predicate's own geometric test
(``SiteObject.under`` for On, ``SiteObject.in_box`` for In; both take the object's body origin
as a point) and prints the box of accepted origins.  Beside it: the object's collision-geom
bounds and where its origin lies in them, and the collision boxes of the fixture that carries
the site that reach into the accepted box.  The contact part of On (object touching the
fixture) is not scanned.  This is how the reasons for libero_90 77, 86, 88, 89 in
docs/experts.md were measured: it answers whether a resting object can satisfy a goal at all.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pipeline.sim.envs import LiberoEnv  # noqa: E402
from pipeline.sim.experts.geometry import aabb  # noqa: E402
from pipeline.sim.experts.goals import describe_target, goal_of  # noqa: E402
from pipeline.sim.experts.scene import body_pos, collision_geoms, geom_corners, site_pos, site_rot  # noqa: E402
from pipeline.sim.suites import check_suite, parse_task_spec  # noqa: E402


def accepted_box(test, centre: np.ndarray, reach: float, step: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Bounds of the origins within ``reach`` of ``centre`` (per axis) that ``test`` accepts: a
    grid of ``step``, then each face refined to ``step / 20`` along the line through the middle
    of the accepted grid points (the goal tests accept boxes, so a face is found on any line)."""
    axes = [np.arange(c - reach, c + reach + 1e-9, step) for c in centre]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    ok = grid[[bool(test(p)) for p in grid]]
    if len(ok) == 0:
        return None
    lo, hi = ok.min(axis=0), ok.max(axis=0)
    mid = (lo + hi) / 2
    fine = step / 20
    for axis in range(3):
        for bounds, outward in ((lo, -1.0), (hi, 1.0)):
            p = mid.copy()
            p[axis] = bounds[axis]
            while abs(p[axis] - centre[axis]) <= reach + step and test(p + outward * fine * np.eye(3)[axis]):
                p[axis] += outward * fine
            bounds[axis] = p[axis]
    return lo, hi


def scan_task(suite: str, task: int | str, reach: float, step: float) -> None:
    with LiberoEnv(suite, task, cameras=False) as env:
        env.reset(0)
        raw = env.raw.env
        print(f"{suite} {env.task.index} {env.task.name}")
        for pred in goal_of(env):
            if pred.name not in ("on", "in") or pred.target not in raw.object_sites_dict:
                continue
            site = raw.object_sites_dict[pred.target]
            pos, mat = site_pos(env, pred.target), site_rot(env, pred.target)
            if pred.name == "on":
                test = lambda p: site.under(pos, mat, p)  # noqa: E731
            else:
                test = lambda p: site.in_box(pos, mat, p)  # noqa: E731
            box = accepted_box(test, pos, reach, step)
            lo, hi = aabb(geom_corners(env, collision_geoms(env, pred.subject)))
            origin = body_pos(env, pred.subject)
            print(f"  ({pred.name} {pred.subject} {pred.target}): site at {np.round(pos, 3)}")
            if box is None:
                print(f"    no origin within {reach} m of the site is accepted")
                continue
            print(f"    accepted origins: x {box[0][0]:.3f}..{box[1][0]:.3f}  y {box[0][1]:.3f}..{box[1][1]:.3f}"
                  f"  z {box[0][2]:.3f}..{box[1][2]:.3f}  (to {step / 20:.4f} m)")
            print(f"    {pred.subject}: size {np.round(hi - lo, 3)}, origin {np.round(origin - lo, 3)} above its "
                  f"lower corner")
            parent = describe_target(env, pred.target).body  # the fixture that carries the site
            if parent is None:
                continue
            for g in collision_geoms(env, parent):
                glo, ghi = aabb(geom_corners(env, [int(g)]))
                if np.all(ghi > box[0] - 0.05) and np.all(glo < box[1] + 0.05):
                    print(f"    {env.sim.model.geom_id2name(int(g)) or g}: {np.round(glo, 3)} .. {np.round(ghi, 3)}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True, type=check_suite)
    parser.add_argument("--task", action="append", required=True, type=parse_task_spec,
                        help="task index or LIBERO name (repeat for several)")
    parser.add_argument("--reach", type=float, default=0.3, help="half extent (m) of the scanned cube")
    parser.add_argument("--step", type=float, default=0.01, help="grid step (m)")
    args = parser.parse_args(argv)
    if args.step <= 0 or args.reach <= 0:
        parser.error("--step and --reach must be > 0")
    for task in args.task:
        scan_task(args.suite, task, args.reach, args.step)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
