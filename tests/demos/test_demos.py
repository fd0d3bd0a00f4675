"""Demonstration storage, the importer, recording and resumable generation.

Storage and scheduling tests use demos made here with real arrays (no sim); the sim tests record
in the real LIBERO simulator.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from pipeline.cli.generate import add_cli, generate_config_from_args, parse_task_list, run_generate_cli
from pipeline.core.config import RunConfig
from pipeline.core.errors import (
    DemoFileError,
    InitStateOutOfRangeError,
    UnknownSuiteError,
    UnknownTaskError,
    ValidationError,
)
from pipeline.demos.generate import generate_demos
from pipeline.demos.hdf5 import (
    iter_demo_file,
    merge_demo_files,
    open_demo_file,
    read_demo_file,
    read_demo_file_meta,
    read_demo_index,
    write_demo_file,
)
from pipeline.demos.outdir import demo_file_path
from pipeline.demos.record import (
    DemoRecorder,
    Rollout,
    dart_perturb,
    demo_seed,
    model_layout,
    rollout_with_clean_fallback,
    run_rollout,
)
from pipeline.demos.replay import compare_replay_to_live
from pipeline.demos.types import Demo
from tests.factories import (
    LANGUAGE,
    REPO,
    SUITE,
    TASK_NAME,
    SyntheticRecorder,
    generation_cfg,
    make_demo,
    write_official_libero_file,
)

ARRAY_FIELDS = ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_pos", "ee_ori",
                "actions", "states")


def assert_same_demo(a: Demo, b: Demo, executed: bool = True) -> None:
    for name in ARRAY_FIELDS + (("executed_actions",) if executed else ()):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert (a.language, a.suite, a.task_name, a.init_state_index) == (b.language, b.suite, b.task_name, b.init_state_index)


# --------------------------------------------------------------------------------------------
# Demo validation
# --------------------------------------------------------------------------------------------


def test_demo_validation_names_the_field():
    rng = np.random.default_rng(0)
    good = make_demo(rng, 4)
    cases = {
        "agentview_rgb": dict(agentview_rgb=good.agentview_rgb.astype(np.float32)),
        "eye_in_hand_rgb": dict(eye_in_hand_rgb=good.eye_in_hand_rgb[..., :2]),
        "joint_states": dict(joint_states=np.zeros((4, 6))),
        "actions": dict(actions=np.where(np.eye(4, 7) > 0, np.nan, 0.0)),
        "states": dict(states=np.full((4, 11), np.inf)),
        "gripper_states": dict(gripper_states=np.zeros((3, 2))),  # wrong length
        "language": dict(language="  "),
        "init_state_index": dict(init_state_index=-2),
    }
    fields = {name: getattr(good, name) for name in (*ARRAY_FIELDS, "language", "suite", "task_name", "init_state_index")}
    for name, bad in cases.items():
        with pytest.raises(ValidationError, match=name):
            Demo(**(fields | bad))
    # float32 low-dim data is accepted and stored as float64
    demo = Demo(**(fields | {"joint_states": good.joint_states.astype(np.float32)}))
    assert demo.joint_states.dtype == np.float64


def test_a_failed_noisy_expert_falls_back_to_the_clean_one():
    def rollout(ok: bool) -> Rollout:
        return Rollout(states=np.zeros((2, 3)), actions=np.zeros((2, 7)), executed_actions=np.zeros((2, 7)),
                       success=ok, success_step=1 if ok else None, finished=True)

    def runner(ok_at: set[float]):
        asked: list[float] = []

        def run(std: float) -> Rollout:
            asked.append(std)
            return rollout(std in ok_at)

        return run, asked

    run, asked = runner({0.1, 0.0})
    assert rollout_with_clean_fallback(run, 0.1)[1] == 0.1 and asked == [0.1]  # noisy success: kept as is
    run, asked = runner({0.0})
    got, noise = rollout_with_clean_fallback(run, 0.1)
    assert got.kept and noise == 0.0 and asked == [0.1, 0.0]  # noisy failure: the clean expert records it
    run, asked = runner(set())
    got, noise = rollout_with_clean_fallback(run, 0.1)
    assert not got.kept and noise == 0.1 and asked == [0.1, 0.0]  # both fail: the noisy failure is reported
    run, asked = runner(set())
    assert rollout_with_clean_fallback(run, 0.0)[1] == 0.0 and asked == [0.0]  # clean runs are not repeated


def test_dart_perturb_clips_and_keeps_clean_when_off():
    rng = np.random.default_rng(0)
    clean = np.array([0.99, -0.99, 0.0, 0.2, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(dart_perturb(clean, 0.0, rng), clean)
    noisy = np.stack([dart_perturb(clean, 0.3, rng) for _ in range(2000)])
    assert noisy.min() >= -1.0 and noisy.max() <= 1.0
    assert abs(np.std(noisy[:, 2]) - 0.3) < 0.03  # unclipped dims carry the requested std
    assert demo_seed(1, SUITE, 0, 3) == demo_seed(1, SUITE, 0, 3) != demo_seed(1, SUITE, 0, 4)


# --------------------------------------------------------------------------------------------
# HDF5 round trip and LIBERO's layout
# --------------------------------------------------------------------------------------------


def test_hdf5_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    demos = [make_demo(rng, n, init=i) for i, n in zip((3, 0, 7), (5, 9, 1))]
    path = write_demo_file(tmp_path / "x" / f"{TASK_NAME}_demo.hdf5", demos)
    back = read_demo_file(path)
    assert [d.key for d in back] == ["demo_0", "demo_1", "demo_2"]
    for a, b in zip(demos, back):
        assert_same_demo(a, b)
        assert b.expert_seed == a.expert_seed and b.dart_noise_std == a.dart_noise_std
        np.testing.assert_array_equal(b.dones, np.eye(len(a))[-1].astype(np.uint8))
    # LIBERO's keys and attributes are there for LIBERO's own loaders
    with h5py.File(path) as f:
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == LANGUAGE
        assert data.attrs["total"] == 15 and data.attrs["num_demos"] == 3
        assert data["demo_1"].attrs["num_samples"] == 9
        np.testing.assert_array_equal(data["demo_1/obs/ee_states"][()], demos[1].ee_states)
        np.testing.assert_array_equal(data["demo_1"].attrs["init_state"], demos[1].states[0])
        assert data["demo_0/obs/agentview_rgb"].dtype == np.uint8
    assert [(e.key, e.num_samples, e.init_state_index) for e in read_demo_index(path)] == [
        ("demo_0", 5, 3), ("demo_1", 9, 0), ("demo_2", 1, 7)]
    with open_demo_file(path) as reader:  # lazy reading, one demo at a time
        assert len(reader) == 3 and reader.meta.ours and reader.meta.task_name == TASK_NAME
        assert_same_demo(reader.read("demo_2"), demos[2])
    assert sum(1 for _ in iter_demo_file(path)) == 3


def test_merge_copies_demos_without_decoding(tmp_path):
    rng = np.random.default_rng(2)
    a, b = make_demo(rng, 4, init=5), make_demo(rng, 6, init=2)
    pa, pb = write_demo_file(tmp_path / "a.hdf5", [a]), write_demo_file(tmp_path / "b.hdf5", [b])
    merged = merge_demo_files([(pb, "demo_0"), (pa, "demo_0")], tmp_path / "m.hdf5", read_demo_file_meta(pa))
    back = read_demo_file(merged)
    assert_same_demo(back[0], b)
    assert_same_demo(back[1], a)
    with h5py.File(merged) as f:
        assert f["data"].attrs["total"] == 10


@pytest.mark.parametrize("with_ee_split", [True, False])
def test_importer_reads_official_libero_layout(tmp_path, with_ee_split):
    rng = np.random.default_rng(3)
    path = tmp_path / f"{TASK_NAME}_demo.hdf5"
    episodes = write_official_libero_file(path, rng, n_demos=12, with_ee_split=with_ee_split)
    demos = read_demo_file(path)
    # demo_10 and demo_11 come after demo_9 (numeric, not lexicographic, order)
    assert [d.key for d in demos] == [f"demo_{i}" for i in range(12)]
    for ep, demo in zip(episodes, demos):
        for key in ("agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "actions", "states"):
            np.testing.assert_array_equal(getattr(demo, key), ep[key], err_msg=key)
        np.testing.assert_array_equal(demo.ee_pos, ep["ee_states"][:, :3])
        np.testing.assert_array_equal(demo.ee_ori, ep["ee_states"][:, 3:])
        assert demo.language == "pick the alphabet soup and place it in the basket"  # from problem_info
        assert (demo.suite, demo.task_name, demo.init_state_index) == (SUITE, TASK_NAME, None)
        assert demo.executed_actions is None and demo.expert_seed is None
    assert not read_demo_file_meta(path).ours


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


def test_missing_and_non_hdf5_files(tmp_path):
    with pytest.raises(DemoFileError, match="does not exist"):
        read_demo_file(tmp_path / "nope.hdf5")
    text = tmp_path / "text.hdf5"
    text.write_text("not hdf5 at all")
    with pytest.raises(DemoFileError, match="not an HDF5 file"):
        read_demo_file(text)
    with h5py.File(tmp_path / "other.hdf5", "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    with pytest.raises(DemoFileError, match="missing group 'data'"):
        read_demo_file(tmp_path / "other.hdf5")


def test_truncated_files_fail_clearly_at_every_offset(tmp_path):
    rng = np.random.default_rng(4)
    path = write_demo_file(tmp_path / "full.hdf5", [make_demo(rng, 6, init=i) for i in range(3)])
    size = path.stat().st_size
    for offset in (0, 8, 512, 4096, size // 3, size // 2, size - 100, size - 1):
        cut = tmp_path / f"cut_{offset}.hdf5"
        shutil.copy(path, cut)
        os.truncate(cut, offset)
        with pytest.raises(DemoFileError, match=str(cut.name)):
            read_demo_file(cut)


def test_corrupted_bytes_never_read_back_silently_different(tmp_path):
    rng = np.random.default_rng(5)
    demos = [make_demo(rng, 6, init=i) for i in range(2)]
    path = write_demo_file(tmp_path / "good.hdf5", demos, compression=None)
    raw = path.read_bytes()
    n_errors = 0
    for offset in np.linspace(2048, len(raw) - 64, 25).astype(int):
        bad = tmp_path / "bad.hdf5"
        bad.write_bytes(raw[:offset] + bytes(b ^ 0xFF for b in raw[offset:offset + 16]) + raw[offset + 16:])
        try:
            back = read_demo_file(bad)
        except DemoFileError:
            n_errors += 1
            continue
        for a, b in zip(demos, back):  # the flip hit unused bytes: data must be intact
            assert_same_demo(a, b)
    assert n_errors > 0


def test_missing_keys_and_mismatched_lengths_name_the_problem(tmp_path):
    rng = np.random.default_rng(6)
    path = write_demo_file(tmp_path / "good.hdf5", [make_demo(rng, 5, init=i) for i in range(2)])

    def broken(name: str, edit) -> Path:
        target = tmp_path / f"{name}.hdf5"
        shutil.copy(path, target)
        with h5py.File(target, "a") as f:
            edit(f["data"])
        return target

    with pytest.raises(DemoFileError, match=r"demo_1: missing key 'obs/joint_states'"):
        read_demo_file(broken("nojoint", lambda d: d["demo_1/obs"].__delitem__("joint_states")))
    with pytest.raises(DemoFileError, match=r"demo_0: missing key 'actions'"):
        read_demo_file(broken("noactions", lambda d: d["demo_0"].__delitem__("actions")))

    def drop_ee(d):
        for key in ("ee_pos", "ee_states"):
            del d[f"demo_0/obs/{key}"]

    with pytest.raises(DemoFileError, match=r"demo_0: missing key 'obs/ee_pos'"):
        read_demo_file(broken("noee", drop_ee))

    def shorten_states(d):
        states = d["demo_1/states"][()]
        del d["demo_1/states"]
        d["demo_1"].create_dataset("states", data=states[:3])

    with pytest.raises(DemoFileError, match=r"demo_1: invalid demo: .*'states': 3"):
        read_demo_file(broken("short", shorten_states))
    with pytest.raises(DemoFileError, match="problem_info"):
        read_demo_file(broken("noinfo", lambda d: d.attrs.__delitem__("problem_info")))
    with pytest.raises(DemoFileError, match="no demo_<i> groups"):
        read_demo_file(broken("empty", lambda d: [d.__delitem__(k) for k in list(d.keys())]))


def test_unknown_suite_task_and_init_index():
    cfg = RunConfig()
    with pytest.raises(UnknownSuiteError, match="libero_nope"):
        DemoRecorder("libero_nope", 0, cfg)
    with pytest.raises(UnknownTaskError, match="99"):
        DemoRecorder(SUITE, 99, cfg)
    with pytest.raises(UnknownTaskError, match="no_such_task"):
        generate_demos(SUITE, ["no_such_task"], cfg, progress=False)
    recorder = DemoRecorder(SUITE, 0, cfg)
    with pytest.raises(InitStateOutOfRangeError, match="got 50"):
        recorder.rollout(50, seed=0)  # raised before any env is built
    assert recorder._sim_env is None


def test_empty_or_foreign_demo_lists_are_refused(tmp_path):
    rng = np.random.default_rng(7)
    with pytest.raises(ValidationError, match="no demos"):
        write_demo_file(tmp_path / "e.hdf5", [])
    with pytest.raises(ValidationError, match="demo 1 is of"):
        write_demo_file(tmp_path / "m.hdf5", [make_demo(rng, 3), make_demo(rng, 3, task_name="other_task")])
    assert not (tmp_path / "m.hdf5").exists() and not list(tmp_path.glob(".*.tmp"))


# --------------------------------------------------------------------------------------------
# Killed midway
# --------------------------------------------------------------------------------------------

KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import h5py, numpy as np
    sys.path.insert(0, {repo!r})
    from tests.factories import make_demo
    from pipeline.demos.hdf5 import write_demo_file
    path = {path!r}
    rng = np.random.default_rng(0)
    write_demo_file(path, [make_demo(rng, 4, init=0)])          # the previous, complete file
    original = h5py.Group.create_dataset
    calls = []
    def slow_create(self, *args, **kwargs):                    # slow the next write down
        calls.append(1)
        if len(calls) == 3:
            print("WRITING", flush=True)
            time.sleep(60)
        return original(self, *args, **kwargs)
    h5py.Group.create_dataset = slow_create
    write_demo_file(path, [make_demo(rng, 8, init=i) for i in range(5)])
    """
)


def test_killed_while_writing_leaves_previous_complete_file(tmp_path):
    path = tmp_path / "task_demo.hdf5"
    script = KILL_SCRIPT.format(repo=str(REPO), path=str(path))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "WRITING", line
        temps = list(tmp_path.glob(".*.tmp"))
        assert len(temps) == 1  # the new file is being written under a temp name
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    demos = read_demo_file(path)
    assert len(demos) == 1 and len(demos[0]) == 4  # the previous file, complete


# --------------------------------------------------------------------------------------------
# Generation: resume, deployment init states, failures (real files, a synthetic recorder)
# --------------------------------------------------------------------------------------------


class FallbackRecorder(SyntheticRecorder):
    """As SyntheticRecorder, but the demos of odd init states come out clean, as the recorder's
    clean fallback labels them."""

    def record(self, init: int, seed: int):
        demo, rollout = super().record(init, seed)
        if demo is not None:
            demo.dart_noise_std = 0.0 if init % 2 else 0.1
        return demo, rollout


def test_the_report_counts_demos_recorded_clean_under_dart(tmp_path):
    cfg = generation_cfg(tmp_path, n_demos=4)
    cfg.demos.dart_noise_std = 0.1
    report = generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=FallbackRecorder).tasks[0]
    # train init states 10..19, 12 and 16 fail: the demos are 10, 11, 13, 14; 11 and 13 are clean
    assert report.n_demos == 4 and report.clean_fallbacks == 2
    assert [e.dart_noise_std for e in read_demo_index(report.path)] == [0.1, 0.0, 0.0, 0.1]
    summary = generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=FallbackRecorder).summary()
    assert "clean" in summary.splitlines()[0]


def requested(out_dir: Path) -> list[tuple[int, int]]:
    pairs = []
    for log in out_dir.glob("requests_*.txt"):
        pairs += [tuple(map(int, line.split())) for line in log.read_text().split("\n") if line]
    return pairs


def test_generation_resumes_and_never_uses_deployment_init_states(tmp_path):
    cfg = generation_cfg(tmp_path, n_demos=3)
    report = generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder)
    task = report.tasks[0]
    # train init states are 10..19; the recorder fails on 12 and 16, so the run moves on to 13
    assert (task.written, task.skipped, task.failed, task.n_demos) == (3, 0, 1, 3)
    assert task.failed_init_states == [12]
    path = demo_file_path(tmp_path, SUITE, TASK_NAME)
    assert [e.init_state_index for e in read_demo_index(path)] == [10, 11, 13]
    assert not list((tmp_path / SUITE / ".parts" / TASK_NAME).glob("*.hdf5"))  # shards merged
    n_requests = len(requested(tmp_path))

    again = generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder).tasks[0]
    assert (again.written, again.skipped) == (0, 3)
    assert len(requested(tmp_path)) == n_requests  # nothing was recorded again

    # A run killed after writing a shard (and mid-way through another write) resumes from it.
    cfg.demos.n_demos_per_task = 6
    shard_dir = tmp_path / SUITE / ".parts" / TASK_NAME
    rng = np.random.default_rng(demo_seed(cfg.seed, SUITE, 0, 15))
    write_demo_file(shard_dir / "init_15.hdf5", [make_demo(rng, 4, init=15)], read_demo_file_meta(path))
    (shard_dir / ".init_17.hdf5.abc.tmp").write_bytes(b"half a file")
    more = generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder).tasks[0]
    assert (more.written, more.skipped, more.n_demos) == (2, 4, 6)
    assert [e.init_state_index for e in read_demo_index(path)] == [10, 11, 13, 14, 15, 17]
    assert not list(shard_dir.glob(".*.tmp"))

    asked = requested(tmp_path)
    assert {init for _, init in asked} <= set(cfg.env.train_init_states())
    assert not {init for _, init in asked} & set(cfg.env.deploy_init_states)
    assert len(asked) == len(set(asked))  # no init state was recorded twice

    # Exhausting the train init states is reported, not looped on.
    cfg.demos.n_demos_per_task = 20
    short = generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder).tasks[0]
    assert not short.complete and (short.n_demos, short.failed) == (8, 2)  # 10 train states, 2 fail


GENERATE_SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {repo!r})
    from tests.factories import SyntheticRecorder, generation_cfg
    from pipeline.demos.generate import generate_demos
    from pathlib import Path
    if __name__ == "__main__":
        generate_demos({suite!r}, [0], generation_cfg(Path({out!r}), n_demos=5), progress=False,
                       recorder_factory=SyntheticRecorder)
    """
)


def test_generation_killed_midway_resumes_without_redoing_demos(tmp_path):
    script = GENERATE_SCRIPT.format(repo=str(REPO), suite=SUITE, out=str(tmp_path))
    env = dict(os.environ, SYNTHETIC_RECORD_SECONDS="0.3")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, env=env)
    shard_dir = tmp_path / SUITE / ".parts" / TASK_NAME
    try:
        deadline = time.time() + 120
        while len(list(shard_dir.glob("init_*.hdf5"))) < 2 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    shards = sorted(int(p.name.split("_")[1].split(".")[0]) for p in shard_dir.glob("init_*.hdf5"))
    assert len(shards) >= 2 and not demo_file_path(tmp_path, SUITE, TASK_NAME).exists()  # killed before the merge
    for shard in shard_dir.glob("init_*.hdf5"):
        assert len(read_demo_file(shard)) == 1  # every shard on disk is complete
    report = generate_demos(SUITE, [0], generation_cfg(tmp_path, n_demos=5), progress=False,
                            recorder_factory=SyntheticRecorder).tasks[0]
    assert report.n_demos == 5 and report.skipped == len(shards) and report.written == 5 - len(shards)
    this_run = (tmp_path / f"requests_{os.getpid()}.txt").read_text().split()[1::2]
    redone = [int(init) for init in this_run if int(init) in shards]
    assert not redone  # the killed run's demos were kept, not recorded again
    inits = [e.init_state_index for e in read_demo_index(report.path)]
    assert inits == sorted(inits) and len(set(inits)) == 5


def test_generation_refuses_to_mix_settings(tmp_path):
    cfg = generation_cfg(tmp_path, n_demos=1)
    generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder)
    cfg.demos.dart_noise_std += 0.1
    cfg.demos.n_demos_per_task = 2
    with pytest.raises(DemoFileError, match="dart_noise_std"):
        generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder)


def test_generation_in_parallel_processes(tmp_path):
    """Two spawned workers share two tasks; each task file ends up complete and ordered."""
    cfg = generation_cfg(tmp_path, n_demos=2, n_workers=2)
    report = generate_demos(SUITE, [0, 1], cfg, progress=False, recorder_factory=SyntheticRecorder)
    assert [t.n_demos for t in report.tasks] == [2, 2]
    logs = list(tmp_path.glob("requests_*.txt"))
    assert logs and f"requests_{os.getpid()}.txt" not in {p.name for p in logs}  # recorded in workers
    for t in report.tasks:
        inits = [e.init_state_index for e in read_demo_index(t.path)]
        assert inits == sorted(inits) and not set(inits) & set(cfg.env.deploy_init_states)


def test_generate_command_options_reach_the_config(tmp_path):
    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    args = parser.parse_args(["generate", "--suite", "libero_goal", "--tasks", "0,2,open_the_middle_drawer_of_the_cabinet",
                              "--n-demos", "3", "--out-dir", str(tmp_path), "--workers", "2", "--dart-noise", "0.25",
                              "--seed", "5", "--no-progress"])
    assert args.func is run_generate_cli
    cfg = generate_config_from_args(args)
    assert (cfg.suite, cfg.demos.n_demos_per_task, cfg.demos.out_dir, cfg.demos.n_workers) == ("libero_goal", 3, str(tmp_path), 2)
    assert (cfg.demos.dart_noise_std, cfg.seed) == (0.25, 5)
    assert parse_task_list(args.tasks) == [0, 2, "open_the_middle_drawer_of_the_cabinet"]


# --------------------------------------------------------------------------------------------
# Real simulator
# --------------------------------------------------------------------------------------------


class FixedReach:
    """A fixed open-loop action sequence (down and sideways, then close): drives the recorder's
    machinery through the real sim without depending on an expert's success."""

    def __init__(self, n_steps: int) -> None:
        self.n_steps, self.t = n_steps, 0

    def act(self) -> np.ndarray:
        self.t += 1
        down = self.t <= self.n_steps // 2
        return np.array([0.3, -0.2, -0.5 if down else 0.3, 0.0, 0.0, 0.1, -1.0 if down else 1.0])

    @property
    def finished(self) -> bool:
        return self.t >= self.n_steps


@pytest.mark.sim
def test_replayed_observations_equal_a_live_camera_run(tmp_path):
    """Pass 1 without cameras + pass 2 replay rendering == stepping a camera env live, bit for bit.

    libero_goal: its fixtures (cabinet, stove, rack) are placed at random into the model at every
    reset, so this also checks that the recording's layout travels with the demo."""
    cfg = RunConfig()
    suite = "libero_goal"
    with DemoRecorder(suite, 0, cfg) as recorder:
        rollout = run_rollout(recorder.sim_env, 5, lambda env: FixedReach(10), cfg.env.step_cap(suite),
                              dart_noise_std=0.2, noise_rng=np.random.default_rng(0))
        assert len(rollout.actions) == 10 and rollout.finished and not rollout.kept  # no success, rejected
        assert not np.allclose(rollout.actions, rollout.executed_actions)  # noise was executed ...
        np.testing.assert_array_equal(rollout.actions[0], FixedReach(10).act())  # ... the label is clean
        demo = recorder.to_demo(rollout, 5, seed=0)
        np.testing.assert_array_equal(demo.model_body_pos, model_layout(recorder.sim_env)[0])
        assert demo.agentview_rgb.shape == (10, 128, 128, 3) and demo.agentview_rgb.std() > 10
        assert demo.eye_in_hand_rgb.std() > 10
        comparison = compare_replay_to_live(demo, recorder.render_env)  # the camera env, stepped live
    summary = comparison.summary()
    for name in ("state_max_abs", "joint_max_abs", "gripper_max_abs", "ee_pos_max_abs",
                 "agentview_max_abs", "eye_in_hand_max_abs"):
        assert summary[name] == 0.0, (name, summary)
    assert summary["n_steps_compared"] == 10
    back = read_demo_file(write_demo_file(tmp_path / "real.hdf5", [demo]))[0]
    assert_same_demo(back, demo)
    np.testing.assert_array_equal(back.model_body_quat, demo.model_body_quat)


@pytest.mark.sim
@pytest.mark.slow
def test_record_one_real_expert_demo(tmp_path):
    """The real expert, end to end through generate_demos: one libero_object demo, then a resume."""
    cfg = RunConfig()
    cfg.demos.out_dir = str(tmp_path)
    cfg.demos.n_demos_per_task = 1
    cfg.demos.n_workers = 1
    cfg.demos.dart_noise_std = 0.05
    report = generate_demos(SUITE, [0], cfg, progress=False).tasks[0]
    assert report.n_demos == 1, report
    (demo,) = read_demo_file(report.path)
    assert demo.init_state_index in cfg.env.train_init_states()
    assert demo.language == LANGUAGE and demo.task_name == TASK_NAME
    assert 20 < len(demo) <= cfg.env.step_cap(SUITE)
    assert np.all(np.abs(demo.actions) <= 1.0) and demo.dart_noise_std == 0.05
    assert demo.agentview_rgb.shape[1:] == (128, 128, 3)
    again = generate_demos(SUITE, [0], cfg, progress=False).tasks[0]
    assert (again.written, again.skipped) == (0, 1)


@pytest.mark.sim
@pytest.mark.slow
def test_a_drawer_demo_under_dart_noise_is_recorded_clean():
    """The drawer expert fails under the default DART noise (docs/experts.md); the recorder keeps
    the clean expert's demo of the same init state and seed, labelled as clean."""
    cfg = RunConfig()
    assert cfg.demos.dart_noise_std > 0
    with DemoRecorder("libero_goal", "open_the_middle_drawer_of_the_cabinet", cfg) as recorder:
        noisy = recorder.rollout(0, seed=3)
        assert not noisy.kept  # the premise: if the expert learns to survive the noise, this test has to change
        rollout, noise = rollout_with_clean_fallback(lambda std: recorder.rollout(0, seed=3, dart_noise_std=std),
                                                     cfg.demos.dart_noise_std)
        assert rollout.kept and noise == 0.0
        np.testing.assert_array_equal(rollout.actions, rollout.executed_actions)  # nothing perturbed


def test_generation_refuses_files_with_deployment_init_states(tmp_path):
    cfg = generation_cfg(tmp_path, n_demos=2)
    generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder)
    cfg.env.deploy_init_states = [10, 11, 12]  # now the file's demos 10, 11 are deployment states
    cfg.demos.n_demos_per_task = 3
    with pytest.raises(DemoFileError, match=r"init states \[10, 11\].*deployment"):
        generate_demos(SUITE, [0], cfg, progress=False, recorder_factory=SyntheticRecorder)
