"""Motion primitives (pure maths), BDDL goal parsing, expert dispatch, and the pick-and-place
expert on the real simulator."""

from __future__ import annotations

import contextlib
import math
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.core.config import DemoConfig
from pipeline.core.errors import UnknownNameError, ValidationError
from pipeline.sim.envs import LiberoEnv
from pipeline.sim.experts import entry_for, make_expert
from pipeline.sim.experts.geometry import (
    PALM_HALF_U,
    axis_angle_from_matrix,
    box_overlap,
    finger_axis,
    nearest_equivalent_yaw,
    rotation_error,
    rotz,
    top_down_rotation,
    width_along,
    yaw_of_finger_axis,
)
from pipeline.sim.experts.goals import GoalPredicate, achievement_order, goal_of, parse_goal
from pipeline.sim.experts.grasp import GraspPlan, HeldBy, overhead_escape, pinched_extent
from pipeline.sim.experts.lean import lean_plan, wedge_angle
from pipeline.sim.experts.pick_place import PickPlaceExpert
from pipeline.sim.experts import primitives
from pipeline.sim.experts.primitives import ExpertContext, Pose, RestingOn, pose_action
from pipeline.sim.experts.roofed import (BOARD_CLEARANCE, FINGER_HALF_V, PALM_UNDERSIDE, RoofedRegion,
                                         grip_for_side_insertion, hand_reach, length_in_turn, needed_depth,
                                         slide_bottom, topple_plan)
from pipeline.sim.experts.scene import RobotState, body_pos
from pipeline.sim.suites import get_task

# ----------------------------------------------------------------------------- pure maths


def test_top_down_rotation_points_down_and_fingers_follow_yaw():
    for yaw in (-1.2, 0.0, 0.4, 1.5):
        r = top_down_rotation(yaw)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-12)  # approach axis down
        np.testing.assert_allclose(finger_axis(r), [-math.sin(yaw), math.cos(yaw), 0], atol=1e-12)
        assert yaw_of_finger_axis(finger_axis(r)) == pytest.approx(yaw)


def test_nearest_equivalent_yaw_uses_the_half_turn_symmetry():
    assert nearest_equivalent_yaw(1.5, -1.5) == pytest.approx(1.5 - math.pi)
    assert nearest_equivalent_yaw(0.2, 0.0) == pytest.approx(0.2)


def test_rotation_error_is_the_world_axis_angle_between_rotations():
    cur = top_down_rotation(0.3)
    tgt = rotz(0.5) @ cur
    np.testing.assert_allclose(rotation_error(tgt, cur), [0, 0, 0.5], atol=1e-12)
    # near a half turn the axis is still recovered
    half = rotz(math.pi - 1e-9)
    np.testing.assert_allclose(np.abs(axis_angle_from_matrix(half)), [0, 0, math.pi], atol=1e-6)


def test_pose_action_decelerates_near_target_and_clips_far_away():
    rot = top_down_rotation(0.0)
    far = pose_action(np.zeros(3), rot, np.array([0.5, 0, 0]), rot, 1.0, max_speed=0.6)
    assert far[:3] == pytest.approx([0.6, 0, 0])
    assert far[6] == 1.0 and np.allclose(far[3:6], 0)
    near = pose_action(np.zeros(3), rot, np.array([0.004, 0, 0]), rot, -1.0, max_speed=0.6, pos_gain=2.5)
    assert 0 < near[0] < 0.25
    closer = pose_action(np.zeros(3), rot, np.array([0.001, 0, 0]), rot, -1.0, max_speed=0.6, pos_gain=2.5)
    assert closer[0] < near[0]
    turn = pose_action(np.zeros(3), rot, np.zeros(3), rotz(0.1) @ rot, -1.0)
    np.testing.assert_allclose(turn[3:6], [0, 0, 0.2], atol=1e-9)  # 0.1 rad / 0.5 rad scale


def test_box_overlap_and_width_of_boxes():
    unit = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    cube = (unit * 0.01 + np.array([0.1, 0.0, 0.5]))[None]  # a 2 cm cube at (0.1, 0, 0.5)
    assert box_overlap(cube, np.array([0.1, 0.0]), np.array([1.0, 0, 0]), 0.05, 0.05, 0.0, 1.0) == pytest.approx(8e-6)
    assert box_overlap(cube, np.array([0.3, 0.0]), np.array([1.0, 0, 0]), 0.05, 0.05, 0.0, 1.0) == 0.0
    assert box_overlap(cube, np.array([0.1, 0.0]), np.array([1.0, 0, 0]), 0.05, 0.05, 0.6, 1.0) == 0.0
    assert width_along(cube, np.array([1.0, 1.0, 0])) == pytest.approx(0.02 * math.sqrt(2))


# ----------------------------------------------------------------------------- goals and dispatch


def test_parse_goal_reads_bddl_predicates():
    assert parse_goal(get_task("libero_object", 0).bddl_file) == (
        GoalPredicate("in", ("alphabet_soup_1", "basket_1_contain_region")),
    )
    moka = parse_goal(get_task("libero_different_scenes", 8).bddl_file)
    assert [p.name for p in moka] == ["on", "turnon"]
    with pytest.raises(ValidationError, match="not found"):
        parse_goal("/nonexistent/task.bddl")


@pytest.mark.sim
def test_achievement_order_moves_a_base_before_stacking_on_it_and_keeps_bddl_order_otherwise():
    bodies = {"bowl_1": "bowl_1", "bowl_2": "bowl_2", "tray_region": "tray", "drawer_region": "cabinet",
              "cabinet_top_side": "cabinet", "butter": "butter", "stove": "stove", "stove_region": "stove",
              "pan": "pan", "nowhere": None, "cup": "cup"}
    P = GoalPredicate
    # stack-then-carry in the BDDL: the base goes into the tray first, then the other bowl onto it
    stack = [P("on", ("bowl_1", "bowl_2")), P("in", ("bowl_2", "tray_region"))]
    assert achievement_order(stack, bodies.get) == [1, 0]
    # a drawer is opened before something goes in, and closed after
    assert achievement_order([P("in", ("butter", "drawer_region")), P("open", ("drawer_region",))], bodies.get) == [1, 0]
    assert achievement_order([P("close", ("drawer_region",)), P("in", ("butter", "drawer_region"))], bodies.get) == [1, 0]
    # placing on the cabinet's top is independent of closing its drawer: the BDDL order stands
    top = [P("close", ("drawer_region",)), P("on", ("bowl_1", "cabinet_top_side"))]
    assert achievement_order(top, bodies.get) == [0, 1]
    assert achievement_order([P("turnon", ("stove",)), P("on", ("pan", "stove_region"))], bodies.get) == [0, 1]
    # regions without a body never link two predicates
    assert achievement_order([P("on", ("cup", "nowhere")), P("in", ("bowl_1", "nowhere"))], bodies.get) == [0, 1]
    # a cycle of constraints leaves the BDDL order
    cycle = [P("on", ("bowl_1", "bowl_2")), P("on", ("bowl_2", "bowl_1"))]
    assert achievement_order(cycle, bodies.get) == [0, 1]


def test_dispatch_picks_pick_place_for_on_and_in_goals():
    with LiberoEnv("libero_goal", 6, cameras=False) as env:  # cream cheese in the bowl: (On ...)
        assert entry_for(env, GoalPredicate("on", ("cream_cheese_1", "akita_black_bowl_1"))).name == "pick_place"
        # articulated goals are not pick-and-place (another expert claims them, or none does)
        try:
            entry = entry_for(env, GoalPredicate("open", ("wooden_cabinet_1_top_region",)))
            assert entry.name != "pick_place"
        except UnknownNameError as exc:
            assert "open" in str(exc)


def test_post_ready_waits_out_a_one_step_contact_flicker(monkeypatch):
    """While the held object is lowered, one step that reads it as not held (a finger-contact
    flicker) does not start the post-success phase; two steps in a row do, and so does ``lowered``.
    Steps count, not calls: a ``SequenceExpert`` asks its running part, and the part's own ``act``
    asks again in the same step."""
    with LiberoEnv("libero_object", 1, cameras=False, settle_steps=0) as env:
        env.reset(0)
        expert = PickPlaceExpert(env, goal_of(env)[0], ExpertContext(env, np.random.default_rng(0), DemoConfig()))
        held = iter([True, False, True, False, False])
        monkeypatch.setattr(expert, "holding", lambda: next(held))
        ready = []
        for step in range(5):
            expert.n_steps = step
            ready.append(expert.post_ready())
        assert ready == [False, False, False, False, True]
        # a flicker on one step, asked twice on that step, is still one step
        held = iter([True, False, False, True])
        answers = []
        for step in (10, 11, 11, 12):
            expert.n_steps = step
            answers.append(expert.post_ready())
        assert answers == [False, False, False, False]
        # two unheld checks with steps between them (the goal broke, then held again) are two
        # separate flickers, not two steps in a row
        held = iter([False, False, False])
        answers = []
        for step in (20, 30, 31):
            expert.n_steps = step
            answers.append(expert.post_ready())
        assert answers == [False, False, True]
        expert.lowered = True
        assert expert.post_ready()


# ----------------------------------------------------------------------------- real sim


def _run(suite: str, task: int | str, init: int, seed: int | list[int] = 0, cfg: DemoConfig | None = None):
    with LiberoEnv(suite, task, cameras=False) as env:
        env.reset(init)
        expert = make_expert(env, np.random.default_rng(seed), cfg or DemoConfig())
        actions = []
        while not expert.finished:
            a = expert.act()
            assert a.shape == (7,) and np.all(np.abs(a) <= 1.0 + 1e-9)
            actions.append(a)
            env.step(a)
        return expert, env.success(), np.array(actions)


@contextlib.contextmanager
def _sequence_expert(task: str):
    """A libero_90 task's env on init state 0 and its expert (seed 0)."""
    with LiberoEnv("libero_90", task, cameras=False) as env:
        env.reset(0)
        yield env, make_expert(env, np.random.default_rng(0), DemoConfig())


@pytest.mark.sim
def test_pick_place_expert_puts_cream_cheese_in_basket():
    expert, success, actions = _run("libero_object", 1, 0)
    assert expert.succeeded and success
    assert len(actions) <= 280
    # gradual gripper phase changes: the closing label ramps over several steps
    g = actions[:, 6]
    assert len(np.unique(np.round(g, 3))) > 4
    # released at the end (post-success phase)
    assert g[-1] == -1.0


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize(
    "suite,task,init",
    [
        ("libero_spatial", 0, 1),  # bowl onto the plate (rim grasp)
        ("libero_goal", 6, 2),  # cream cheese into the bowl
        ("libero_goal", 2, 0),  # wine bottle on top of the cabinet
        ("libero_different_scenes", 14, 0),  # red mug on the left plate
    ],
)
def test_pick_place_expert_on_other_kinds(suite, task, init):
    expert, success, _ = _run(suite, task, init)
    assert expert.succeeded and success, f"{suite}/{task} init {init}"


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.sim
def test_stack_then_carry_goal_puts_the_base_in_the_tray_first():
    """libero_90's "stack the left bowl on the right bowl and place them in the tray": its BDDL
    lists the stacking first, which would leave a stack to carry; the expert moves the base
    bowl into the tray first and then stacks the other bowl on it."""
    with _sequence_expert("LIVING_ROOM_SCENE4_stack_the_left_bowl_on_the_right_bowl_and_place_them_in_the_tray") as (env, expert):
        assert [str(p) for p, _ in expert.parts] == ["(in akita_black_bowl_2 wooden_tray_1_contain_region)",
                                                     "(on akita_black_bowl_1 akita_black_bowl_2)"]
        while not expert.finished:
            env.step(expert.act())
        assert expert.succeeded and env.success()


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize("init", [0, 5])
def test_tall_carton_stays_in_the_basket_after_release(init):
    """The milk carton used to be released as soon as it entered the basket region (4 cm above
    the floor) and to hang on a finger pad under its gable roof; a long post-success phase (the
    hand has released, freed its fingers and risen) must still see it in the basket."""
    expert, success, actions = _run("libero_object", 7, init, cfg=DemoConfig(post_success_steps=40))
    assert expert.succeeded and success, f"milk init {init}"
    assert actions[-1, 6] == -1.0


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize("suite,task,init", [("libero_different_scenes", 16, 1), ("libero_different_scenes", 18, 0)])
def test_book_goes_into_the_caddy_front_compartment(suite, task, init):
    """Narrow ``In`` region: the book is turned onto the compartment's axis (closed loop), its
    footprint centred on the compartment, and lowered in."""
    expert, success, _ = _run(suite, task, init)
    assert expert.succeeded and success, f"{suite}/{task} init {init}"


def test_pinched_extent_sees_what_the_fingers_close_on():
    """A wall of a box-built body is a thin piece, but fingers placed on it close on the body
    beside it; a handle's bar beside the body is what they close on alone."""
    box = _box
    body = box([0.0, 0.0, 0.05], [0.04, 0.04, 0.05])  # an 8 cm body
    wall = box([0.0, -0.035, 0.05], [0.04, 0.005, 0.05])  # one of its walls, 1 cm thick
    handle = box([0.0, -0.08, 0.08], [0.0065, 0.025, 0.01])  # a 1.3 cm bar sticking out along -y
    corners = np.stack([body, wall, handle])
    across_y = np.array([1.0, 0.0, 0.0])  # finger axis along x
    lo, hi, mask = pinched_extent(corners, np.array([0.0, -0.09, 0.08]), across_y)
    assert hi - lo == pytest.approx(0.013) and mask.tolist() == [False, False, True]
    lo, hi, mask = pinched_extent(corners, np.array([0.0, -0.035, 0.08]), across_y)
    assert hi - lo == pytest.approx(0.08) and mask[:2].all()  # on the wall: the body is pinched too
    lo, hi, mask = pinched_extent(corners, np.array([0.3, 0.0, 0.08]), across_y)
    assert lo > hi and not mask.any()  # nothing between the fingers


def _box(centre, half) -> np.ndarray:
    unit = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    return unit * np.asarray(half) + np.asarray(centre)


def test_overhead_escape_slides_a_held_object_out_from_under_an_overhang():
    """A held bowl (10 cm across, top at 1.0) under a drawer's bottom from x = 0.02 on (at 1.05):
    the shortest clear shift goes away from it, far enough that the bowl's footprint plus its
    margin is out from under it.  A piece of the fixture reaching down past the bowl's top
    (a front panel 5 mm from the footprint) is no overhang, and with a wall standing behind the
    bowl no slide is clear: there is no way out."""
    lo, hi = np.array([-0.05, -0.05, 0.95]), np.array([0.05, 0.05, 1.0])
    bottom = _box([0.22, 0.0, 1.06], [0.2, 0.3, 0.01])  # x from 0.02, bottom 1.05
    panel = _box([0.0, 0.06, 1.0], [0.2, 0.005, 0.1])  # 5 mm from the footprint, down to 0.9
    shift = overhead_escape(np.stack([bottom, panel]), np.zeros((0, 8, 3)), lo, hi, 1.3)
    assert shift is not None and shift[0] < 0 and abs(shift[1]) < 1e-9
    assert hi[0] + 0.01 + shift[0] <= 0.02 + 1e-9  # footprint and margin clear of the drawer
    assert np.array_equal(overhead_escape(panel[None], np.zeros((0, 8, 3)), lo, hi, 1.3), np.zeros(3))
    wall = _box([-0.09, 0.0, 0.975], [0.02, 0.3, 0.03])  # standing 1 cm behind the bowl's margin
    assert overhead_escape(bottom[None], wall[None], lo, hi, 1.3) is None  # the only way out is through it


def test_overhead_escape_keeps_the_palm_clear_of_an_overhang_beside_the_object():
    """A small held object (4 cm across) with the fingers along y: the palm reaches 10.5 cm either
    side along y, under a drawer handle bar 7 cm off the object's centre.  The object's own column
    is clear, so without the hand no shift is needed; with it, the shift moves the palm out from
    under the bar (away from it, along y), and a bar above the palm's whole way up is no overhang."""
    lo, hi = np.array([-0.02, -0.02, 0.90]), np.array([0.02, 0.02, 0.93])
    bar = _box([0.0, -0.07, 1.0], [0.05, 0.01, 0.01])  # y -0.08..-0.06, z 0.99..1.01
    none = np.zeros((0, 8, 3))
    assert np.array_equal(overhead_escape(bar[None], none, lo, hi, 1.2), np.zeros(3))
    hand = HeldBy(np.array([0.0, 0.0, 0.915]), np.array([0.0, 1.0, 0.0]), grip_z_top=1.19)
    shift = overhead_escape(bar[None], none, lo, hi, 1.2, hand=hand)
    assert shift is not None and shift[1] > 0 and abs(shift[0]) < 1e-9
    assert -0.06 - shift[1] <= -PALM_HALF_U + 1e-9  # the palm's near end is past the bar
    across = HeldBy(hand.grip, np.array([1.0, 0.0, 0.0]), hand.grip_z_top)  # palm 3.5 cm across y
    assert np.array_equal(overhead_escape(bar[None], none, lo, hi, 1.2, hand=across), np.zeros(3))


def test_resting_on_latches_only_when_held_up_near_the_grasp(monkeypatch):
    """The hand counts as resting on a kept-off fixture when it touches it near the grasp's xy,
    is still above the grasp and has stopped coming down; a hand still descending, one touching
    it far from the grasp, or one with no fixture named never does.  Samples are per sim step."""
    class Clock:
        def __init__(self):
            self.sim = SimpleNamespace(data=SimpleNamespace(time=0.0))

    env, touching = Clock(), [True]
    monkeypatch.setattr(primitives, "in_contact", lambda e, a, b: touching[0])
    hand = [np.array([0.0, 0.0, 1.10])]
    ctx = SimpleNamespace(env=env, state=lambda: RobotState(hand[0], np.eye(3), np.zeros(2)))
    grasp = Pose(np.array([0.01, 0.0, 0.95]), None)

    def run(stop, heights, xy=(0.0, 0.0)):
        for z in heights:
            env.sim.data.time += 0.05
            hand[0] = np.array([xy[0], xy[1], z])
            if stop():
                return True
        return False

    assert not run(RestingOn(ctx, {1}, {2}, lambda: grasp), [1.10, 1.09, 1.08, 1.07, 1.06])  # coming down
    stop = RestingOn(ctx, {1}, {2}, lambda: grasp)
    assert run(stop, [1.10, 1.099, 1.099, 1.098]) and stop.latched and stop()  # held up, latched
    assert not run(RestingOn(ctx, {1}, {2}, lambda: grasp), [1.10] * 6, xy=(0.1, 0.0))  # far from the grasp
    assert not run(RestingOn(ctx, {1}, set(), lambda: grasp), [1.10] * 6)  # no fixture to keep off
    touching[0] = False
    assert not run(RestingOn(ctx, {1}, {2}, lambda: grasp), [1.10] * 6)  # stopped, but touching nothing
    touching[0] = True
    stop = RestingOn(ctx, {1}, {2}, lambda: grasp)
    assert not stop() and not stop() and not stop() and not stop()  # the same step sampled again is one sample


@pytest.mark.slow
@pytest.mark.sim
def test_moka_pot_is_carried_by_its_handle_and_left_on_the_stove():
    """A moka pot is wider than the hand everywhere but at its handle, which is several collision
    pieces in a row; the grasp goes there (not onto a wall of the body, where the fingers would
    land on the pot), and the release waits for the fingers to open before the hand rises (the
    goal holds while the grip relaxes; rising then lifted the pot off the stove)."""
    expert, success, _ = _run("libero_90", "KITCHEN_SCENE3_put_the_moka_pot_on_the_stove", 0)
    assert expert.succeeded and success


@pytest.mark.slow
@pytest.mark.sim
def test_a_bottle_over_the_tilted_rack_slot_is_aimed_at_the_slot_not_past_it():
    """libero_goal 9, init 7 (the benchmark's seed): the rack's goal site is tilted 62 degrees,
    and aimed 3 cm up its axis the bottle came down on a bar of the rack 3.6 cm from the site and
    tipped out as the fingers opened.  The horizontal aim is now 1.5 cm up the axis."""
    expert, success, _ = _run("libero_goal", "put_the_wine_bottle_on_the_rack", 7, seed=[0, 9, 7])
    assert expert.succeeded and success


@pytest.mark.slow
@pytest.mark.sim
def test_a_bottle_too_tall_for_the_drawer_region_is_pushed_over_inside_it():
    """libero_90 32, init 0 (the benchmark's seed): the ketchup stands on the drawer's bottom with
    its origin (half its height up) above the region's top, so LIBERO's In test fails however
    often it is placed; pushed over at 80 % of its height it lies in the drawer and the goal holds."""
    expert, success, _ = _run("libero_90", "KITCHEN_SCENE5_put_the_ketchup_in_the_top_drawer_of_the_cabinet", 0,
                              seed=[0, 32, 0])
    assert expert.succeeded and success


def test_tip_plan_only_for_an_upright_object_too_tall_for_its_region(monkeypatch):
    """``tip.tip_plan`` on stand-in experts: a bottle standing in a drawer region with its origin
    above the region's top tips along the longer axis, toward the side with more room; one
    whose origin is inside, one outside the region, one held, one lying down, or one that would
    be inside standing on the region's floor does not."""
    from pipeline.sim.experts import tip

    def stand_in(lo, hi, origin, held=False, floor=1.06):
        monkeypatch.setattr(tip, "site_pos", lambda env, name: np.array([0.0, 0.0, 1.09]))
        monkeypatch.setattr(tip, "body_pos", lambda env, name: np.asarray(origin, dtype=float))
        monkeypatch.setattr(tip, "surface_height", lambda env, xy, z, exclude: floor)
        return SimpleNamespace(env=None, obj="bottle", target=SimpleNamespace(name="region"), _obj_geom_set=set(),
                               _narrow_region_half=lambda: np.array([0.10, 0.075, 0.03]),
                               holding=lambda: held, obj_bounds=lambda: (np.asarray(lo), np.asarray(hi)))

    standing = ([0.02, -0.02, 1.06], [0.06, 0.02, 1.21]), [0.04, 0.0, 1.135]
    plan = tip.tip_plan(stand_in(*standing[0], standing[1]))
    assert plan is not None and np.allclose(plan.direction, [-1.0, 0.0, 0.0]) and plan.height == pytest.approx(0.15)
    assert tip.tip_plan(stand_in(*standing[0], [0.04, 0.0, 1.10])) is None  # origin inside
    assert tip.tip_plan(stand_in([0.2, -0.02, 1.06], [0.24, 0.02, 1.21], [0.22, 0.0, 1.135])) is None  # outside
    assert tip.tip_plan(stand_in(*standing[0], standing[1], held=True)) is None
    assert tip.tip_plan(stand_in([0.0, -0.02, 1.06], [0.15, 0.02, 1.10], [0.07, 0.0, 1.135])) is None  # lying
    # caught on something above a floor it would stand inside from (a book on a compartment's wall)
    assert tip.tip_plan(stand_in(*standing[0], standing[1], floor=1.0)) is None


@pytest.mark.slow
@pytest.mark.sim
def test_a_goal_of_several_parts_ends_with_the_last_part_s_own_release():
    """libero_different_scenes 8, init 10 (the benchmark's seed): the stove is turned on first and
    the whole goal comes to hold while the moka pot is being lowered onto it.  The sequence then
    ran the generic retreat (open, rise at once), and a finger still under the handle lifted the
    pot off the stove.  The pot's pick-and-place part now finishes with its own release."""
    expert, success, _ = _run("libero_different_scenes", 8, 10, seed=[0, 8, 10])
    assert expert.succeeded and success


@pytest.mark.sim
def test_an_in_drawer_part_brings_the_drawer_open_part_about():
    """"Open the top drawer and put the bowl in it": the drawer-then-place expert opens the
    drawer itself (moving the bowl out of the way first when the opened drawer would block it),
    so the sequence runs only that part; the open part is still checked by the goal."""
    with _sequence_expert("KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it") as (_, expert):
        assert [str(p) for p, _ in expert.parts] == ["(open wooden_cabinet_1_top_region)",
                                                     "(in akita_black_bowl_1 wooden_cabinet_1_top_region)"]
        assert expert._to_do() == [1]


@pytest.mark.slow
@pytest.mark.sim
def test_an_object_the_opened_drawer_would_block_is_moved_aside_first():
    """The chocolate pudding stands in front of the top drawer: pulled out, the drawer leaves no
    way for the hand down to it and up again (the best grasp's overlap grows).  The expert sees
    that before opening, puts the pudding aside, opens the drawer, puts it in and closes it."""
    with LiberoEnv("libero_90", "KITCHEN_SCENE10_put_the_chocolate_pudding_in_the_top_drawer_of_the_cabinet_and_close_it",
                   cameras=False) as env:
        env.reset(0)
        expert = make_expert(env, np.random.default_rng(0), DemoConfig(), max_steps=600)
        pred, entry = expert.parts[0]
        part = entry.build(env, pred, expert.ctx, goal_check=lambda: False, max_steps=600, post_success_steps=8)
        assert part.drawer_would_block() is not None
        start = body_pos(env, "chocolate_pudding_1").copy()
        farthest = 0.0
        while not expert.finished:
            env.step(expert.act())
            farthest = max(farthest, float(np.linalg.norm(body_pos(env, "chocolate_pudding_1")[:2] - start[:2])))
        assert expert.succeeded and env.success()
        assert farthest > 0.05


@pytest.mark.slow
@pytest.mark.sim
def test_a_book_that_only_just_fits_is_aligned_with_the_compartment():
    """The caddy's right compartment is a 12.4 cm square region and the book 11.4 cm long: it
    fits at any yaw by the old test (footprint inside the region), but at its grasp yaw it
    caught the walls and landed on them (0 of 10).  A footprint with under 1.5 cm to spare is
    now turned onto the nearer wall axis and lowered slowly."""
    expert, success, _ = _run("libero_90", "STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_right_compartment_of_the_caddy", 0)
    assert expert.succeeded and success


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize("task", ["KITCHEN_SCENE9_put_the_frying_pan_on_the_cabinet_shelf",
                                  "KITCHEN_SCENE9_put_the_frying_pan_under_the_cabinet_shelf"])
def test_the_pan_slides_into_a_shelf_layer_from_its_open_side(task):
    """A shelf layer has a board over it: a top-down place put the pan on top of the shelf
    (0 of 10 each).  The region is found to be roofed with one open side, and the pan is carried
    in front of it, body first, and slid in under the board."""
    with LiberoEnv("libero_90", task, cameras=False) as env:
        env.reset(0)
        pred = goal_of(env)[0]
        probe = PickPlaceExpert(env, pred, ExpertContext.create(env, np.random.default_rng(0), DemoConfig()),
                                goal_check=lambda: False)
        region = probe.roofed_target()
        assert region is not None and region.roof > region.floor
        assert np.allclose(region.out, [0.0, 1.0, 0.0])  # the shelf opens toward +y
    expert, success, _ = _run("libero_90", task, 0)
    assert expert.succeeded and success


def _shelf_layer() -> RoofedRegion:
    """libero_90 88's top layer (init state 0): 13.5 cm between the board under it and the 5 mm
    board over it, whose edge lies 1 cm before the region's open face; it opens toward -y."""
    return RoofedRegion(centre=np.array([-0.2, 0.3036, 1.0237]), half=np.array([0.15, 0.0856, 0.0674]),
                        out=np.array([0.0, -1.0, 0.0]), floor=0.958, roof=1.0927, roof_top=1.0976, roof_edge=0.2078)


def test_a_standing_object_slides_under_a_board_only_with_room_above_it():
    layer = _shelf_layer()
    assert slide_bottom(layer, 0.05) == pytest.approx(layer.floor + 0.015)  # a pan: 1.5 cm above the floor
    # the 12.2 cm book (1.25 cm of room): held as high as 4 mm under the board allows
    assert slide_bottom(layer, 0.1222) == pytest.approx(layer.roof - 0.004 - 0.1222)
    assert slide_bottom(layer, 0.1344) is None  # the 13.4 cm book: 0.3 mm of room


def test_the_hand_reaches_under_a_board_only_as_far_as_its_fingers_or_palm_stay_in_front():
    layer = _shelf_layer()
    across = np.array([1.0, 0.0, 0.0])  # the finger axis across the way in
    high = layer.roof_top + BOARD_CLEARANCE - PALM_UNDERSIDE + 0.001  # the palm passes over the board
    assert hand_reach(layer, across, 0.024, high) == pytest.approx(layer.roof_edge - FINGER_HALF_V - BOARD_CLEARANCE)
    low = hand_reach(layer, across, 0.024, high - 0.01)  # the palm at the board's height stays out
    assert low < hand_reach(layer, across, 0.024, high) - 0.02
    along = hand_reach(layer, np.array([0.0, 1.0, 0.0]), 0.024, high)  # the fingers one behind the other
    assert along < hand_reach(layer, across, 0.024, high)
    tall = RoofedRegion(layer.centre, layer.half, layer.out, 0.9, 1.3, 1.31, 0.2)  # a roof 40 cm up
    assert hand_reach(tall, across, 0.024, 1.0) == math.inf


def test_a_book_for_a_shelf_layer_is_grasped_near_its_end_under_its_top():
    """The 12.2 cm book standing with its 9.8 cm length along x: grasped at its centre, 3 cm under
    its top, the hand would have to pass under the board to put it in.  The grasp moves toward an
    end, as far as the fingers allow, and up, so that the palm passes over the board; turned with
    its length pointing in, the origin then gets inside the region's open face."""
    layer = _shelf_layer()
    corners = _box([0.0, 0.0, 0.887 + 0.0611], [0.049, 0.0118, 0.0611])[None]
    top = 0.887 + 0.1222
    centred = GraspPlan(np.array([0.0, 0.0, top - 0.03]), 0.0, False, np.array([0.0, 0.0, 0.948]), depth=0.03)
    plan = grip_for_side_insertion(layer, centred, corners, np.array([0.0, 0.0, 0.887]))
    assert plan.steady and plan.yaw == centred.yaw
    lead = abs(plan.pos[0])  # the origin this far ahead of the grip once turned
    assert plan.pos[1] == pytest.approx(0.0) and lead == pytest.approx(0.049 - FINGER_HALF_V - 0.003)
    assert plan.depth < 0.03 and plan.pos[2] == pytest.approx(top - plan.depth)
    bottom = slide_bottom(layer, 0.1222)
    assert bottom + 0.1222 - plan.depth + PALM_UNDERSIDE >= layer.roof_top + BOARD_CLEARANCE  # over the board
    reach = hand_reach(layer, np.array([1.0, 0.0, 0.0]), 0.0236, bottom + 0.1222 - plan.depth)
    assert reach + lead >= needed_depth(layer)
    # lying on its edge, a book's origin (its bottom face's centre) is at one end of its length:
    # the grasp goes to the other end, and the origin leads by more than half the length
    origin_end = np.array([0.049, 0.0, 0.887 + 0.0611])
    plan_edge = grip_for_side_insertion(layer, centred, corners, origin_end)
    assert plan_edge.steady and plan_edge.pos[0] == pytest.approx(-lead)
    # the 13.4 cm book does not fit under the board: the grasp stays as it was
    tall = _box([0.0, 0.0, 0.887 + 0.0672], [0.055, 0.0143, 0.0672])[None]
    assert grip_for_side_insertion(layer, centred, tall, np.array([0.0, 0.0, 0.887])) is centred
    # a 5 cm box whose centred grasp already gets in (the palm at the board's height, it is short
    # and the hand goes in up to the board's edge): unchanged too
    deep = RoofedRegion(layer.centre, layer.half, layer.out, layer.floor, layer.roof, layer.roof_top, 0.35)
    small = _box([0.0, 0.0, 0.912], [0.02, 0.02, 0.025])[None]
    plan_small = GraspPlan(np.array([0.0, 0.0, 0.917]), 0.0, False, np.array([0.0, 0.0, 0.912]), depth=0.02)
    assert grip_for_side_insertion(deep, plan_small, small, np.array([0.0, 0.0, 0.887])) is plan_small


def test_a_book_for_a_low_layer_is_laid_flat_across_its_thickness_out_of_the_open_side():
    """libero_90 89's bottom layer is 6.9 cm high (the table to the board): the 12.2 cm book fits
    neither standing nor on its 9.8 cm edge, only flat (2.4 cm).  It is pushed over across its
    thickness, toward the open side (-y), so that its bottom face, where its origin is, stays on
    the region's side; the hand turns across the push.  A book that fits standing is not laid
    down, nor is one already lying."""
    low = RoofedRegion(centre=np.array([-0.19, 0.3, 0.896]), half=np.array([0.15, 0.085, 0.04]),
                       out=np.array([0.0, -1.0, 0.0]), floor=0.887, roof=0.956, roof_top=0.958, roof_edge=0.208)
    standing = _box([-0.2, 0.0, 0.887 + 0.0611], [0.049, 0.0118, 0.0611])[None]  # thickness along y
    plan = topple_plan(None, "book", standing, low)
    assert plan is not None and plan.across
    assert np.allclose(plan.direction, [0.0, -1.0, 0.0]) and plan.reach == pytest.approx(0.0118)
    assert plan.push == pytest.approx(0.0236 + 0.01) and plan.height == pytest.approx(0.1222)
    assert topple_plan(None, "book", standing, _shelf_layer()) is None  # it fits the top layer standing
    lying = _box([-0.2, 0.0, 0.887 + 0.0118], [0.049, 0.0611, 0.0118])[None]
    assert topple_plan(None, "book", lying, low) is None


def test_the_hand_turns_the_held_length_in_with_the_origin_ahead():
    din = np.array([0.0, 1.0])
    # fingers along the way in, origin 3 cm to the hand's -x: a quarter turn clockwise
    turn = length_in_turn(np.array([-0.03, 0.0]), np.array([0.0, 1.0]), din)
    assert turn == pytest.approx(-math.pi / 2)
    # fingers already across, origin behind the hand: half a turn
    assert abs(length_in_turn(np.array([0.0, -0.03]), np.array([1.0, 0.0]), din)) == pytest.approx(math.pi)
    assert length_in_turn(np.array([0.0, 0.03]), np.array([1.0, 0.0]), din) == pytest.approx(0.0)


@pytest.mark.slow
@pytest.mark.sim
def test_a_book_goes_onto_a_shelf_layer_held_near_its_end_with_the_palm_over_the_board():
    """libero_90 88: the yellow book (12.2 cm) into a 13.5 cm layer.  Grasped at its centre the
    hand would have to pass under the board (0 of 10 before).  Grasped near its end, under its
    top by as little as lets the palm pass over the board, it is slid in with the fingers in front
    of the board's edge and set down on the floor before the hand opens."""
    expert, success, _ = _run("libero_90", "STUDY_SCENE4_pick_up_the_book_on_the_right_and_place_it_on_the_cabinet_shelf", 0)
    assert expert.succeeded and success
    assert expert.plan is not None and expert.plan.steady


@pytest.mark.slow
@pytest.mark.sim
def test_a_book_too_tall_for_a_shelf_layer_is_laid_on_its_edge_first():
    """libero_90 86: the black book stands 13.4 cm tall, 0.3 mm short of its layer; on its edge it
    is 11 cm (0 of 10 before).  Pushed near its top along its length, it falls onto its edge, is
    grasped at the end away from its origin and slid in like the shorter book."""
    expert, success, _ = _run("libero_90", "STUDY_SCENE4_pick_up_the_book_in_the_middle_and_place_it_on_the_cabinet_shelf", 0)
    assert expert.succeeded and success
    assert expert.plan is not None and expert.plan.steady and expert.rest_height < 0.12


@pytest.mark.slow
@pytest.mark.sim
def test_a_book_for_the_bottom_layer_is_laid_flat_and_pushed_in():
    """libero_90 89: the 12.2 cm book under the shelf, into its 6.9 cm bottom layer (0 of 10
    before).  Laid flat across its thickness out of the open side, too wide to grasp lying, it
    is pushed in along the table with its bottom face (its origin) leading."""
    expert, success, _ = _run("libero_90", "STUDY_SCENE4_pick_up_the_book_on_the_right_and_place_it_under_the_cabinet_shelf", 0)
    assert expert.succeeded and success


def test_the_wedge_angle_puts_the_heel_on_the_tall_wall_and_the_face_on_the_low_walls_edge():
    """libero_90 77's back compartment: 6.03 cm between the back wall and the divider, the divider
    8.48 cm above the floor, the black book 2.87 cm thick: wedged at ~21.6 degrees, toe on the
    floor, heel on the back wall and face on the divider's edge (the pose the earlier trace set
    by hand at 20.3 degrees stayed)."""
    a = wedge_angle(0.0603, 0.0848, 0.0287)
    assert a is not None and math.degrees(a) == pytest.approx(21.6, abs=0.2)
    # the box tilted by a about its toe (rotation matrix, toe at the origin): its heel corner is on
    # the tall wall and its +x face crosses the low wall's top edge, gap further on
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])  # (x, z): top toward +x
    heel, up = rot @ np.array([-0.0287, 0.0]), rot @ np.array([0.0, 1.0])
    face_at_ledge = up * (0.0848 / up[1])
    assert face_at_ledge[0] - heel[0] == pytest.approx(0.0603, abs=1e-6) and heel[1] > 0
    assert wedge_angle(0.02, 0.0848, 0.0287) is None  # narrower than the book: it cannot lean
    assert wedge_angle(0.5, 0.0848, 0.0287) is None  # too far to reach the low wall


@pytest.mark.sim
def test_a_book_is_leaned_only_where_standing_it_would_not_be_inside():
    """The caddy's back compartment (libero_90 77) accepts a book leaning on the divider, not one
    standing on its floor; its right compartment (75) accepts a standing one: no lean there."""
    for task, leans in (("STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy", True),
                        ("STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_right_compartment_of_the_caddy", False)):
        with LiberoEnv("libero_90", task, cameras=False) as env:
            env.reset(0)
            probe = PickPlaceExpert(env, goal_of(env)[0], ExpertContext.create(env, np.random.default_rng(0), DemoConfig()),
                                    goal_check=lambda: False)
            plan = lean_plan(probe)
            assert (plan is not None) == leans
            if leans:
                assert math.degrees(plan.angle) == pytest.approx(21.6, abs=1.5) and abs(plan.direction[0]) == 1.0


@pytest.mark.slow
@pytest.mark.sim
def test_a_book_is_leaned_on_the_divider_of_the_caddys_back_compartment():
    """libero_90 77 (= libero_different_scenes 17): standing on the compartment's floor, the
    book's origin is under LIBERO's accepted box (0/10, then 2/10 by lucky perches).  Tilted in
    the hand and let go just short of the wedged pose, it leans on the divider and stays."""
    expert, success, _ = _run("libero_90", "STUDY_SCENE2_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy", 0)
    assert expert.succeeded and success


@pytest.mark.slow
@pytest.mark.sim
def test_a_leaning_book_is_let_go_only_once_it_touches_the_low_wall():
    """libero_different_scenes 17, init state 21 with the benchmark's seed: held at the release
    pose the book was 1-2 mm short of the divider's edge, and let go there it righted itself on
    its toe (01325d2).  Moved toward the divider until it touches, it stays leaning."""
    expert, success, _ = _run("libero_different_scenes", 17, 21, seed=[0, 17, 21])
    assert expert.succeeded and success


@pytest.mark.sim
def test_open_regions_have_no_roof():
    """A basket's region has nothing over it: the usual top-down place."""
    with LiberoEnv("libero_object", 0, cameras=False) as env:
        env.reset(0)
        pred = goal_of(env)[0]
        probe = PickPlaceExpert(env, pred, ExpertContext.create(env, np.random.default_rng(0), DemoConfig()),
                                goal_check=lambda: False)
        assert probe.roofed_target() is None


@pytest.mark.slow
@pytest.mark.sim
def test_a_bowl_under_the_drawer_handle_is_moved_aside_before_the_drawer_opens():
    """"Open the top drawer and put the bowl in it": the bowl stands where the pulled-out drawer's
    handle would be over the hand's way up; the forecast covers the column the hand sweeps while
    lifting, so the bowl is moved aside first (3 of 10 init states succeeded before)."""
    expert, success, _ = _run("libero_90", "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet_and_put_the_bowl_in_it", 0)
    assert expert.succeeded and success


@pytest.mark.slow
@pytest.mark.sim
def test_a_descent_that_runs_out_of_steps_high_goes_on_down():
    """libero_goal 8, init 1 (the benchmark's seed): after a high carry the descent to the plate
    ran out of its steps with the bowl 4 cm above it; released there, the bowl tipped off the
    plate and the re-place ended past the 300-step cap.  The descent now goes on down first."""
    expert, success, _ = _run("libero_goal", "put_the_bowl_on_the_plate", 1, seed=[0, 8, 1])
    assert expert.succeeded and success  # make_expert's budget is libero_goal's 300-step cap


@pytest.mark.slow
@pytest.mark.sim
def test_a_bowl_under_the_opened_drawer_is_taken_out_within_the_cap():
    """libero_goal 3, init 0 (the benchmark's seed): the opened top drawer overhangs the bowl and
    the table has no free spot to move it to first.  The first rim grasp's hand came to rest on
    the drawer and stalled there, and the bowl, lifted straight up, hit the drawer's bottom: it
    succeeded at step 317 against a cap of 300.  Now the resting hand gives that side up at once
    and the held bowl slides out from under the drawer before it rises."""
    expert, success, _ = _run("libero_goal", "open_the_top_drawer_and_put_the_bowl_inside", 0, seed=[0, 3, 0])
    assert expert.succeeded and success  # make_expert's budget is libero_goal's 300-step cap
