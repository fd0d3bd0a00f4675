"""benchmarks/expert_success.py: resumable records and tabulating from them (no simulator)."""

from __future__ import annotations

import json

import pytest

from tests.factories import load_benchmark


@pytest.fixture()
def script(monkeypatch):
    module = load_benchmark("expert_success", monkeypatch)
    ran: list[tuple[str, int, list[int]]] = []

    def fake_run_task(job):
        suite, task, inits, seed, dart_noise_std = job
        ran.append((suite, task, list(inits)))
        return [module.EpisodeRecord(suite, task, f"task{task}", i, i % 2 == 0, 100 + i, 90, 0.0, "Fake", dart_noise_std)
                for i in inits]

    monkeypatch.setattr(module, "run_task", fake_run_task)
    module.ran = ran
    return module


def test_records_resume_and_tabulate_only(script, tmp_path, capsys):
    records = tmp_path / "records.jsonl"
    common = ["--suite", "libero_object", "--tasks", "1,3", "--workers", "1", "--records", str(records)]
    assert script.main(common + ["--inits", "0-1"]) == 0
    assert script.ran == [("libero_object", 1, [0, 1]), ("libero_object", 3, [0, 1])]
    assert len(records.read_text().splitlines()) == 4

    script.ran.clear()
    assert script.main(common + ["--inits", "0-3"]) == 0  # only the missing init states run
    assert script.ran == [("libero_object", 1, [2, 3]), ("libero_object", 3, [2, 3])]
    lines = [json.loads(line) for line in records.read_text().splitlines()]
    assert sorted((r["task"], r["init_state"]) for r in lines) == [(t, i) for t in (1, 3) for i in range(4)]

    script.ran.clear()
    capsys.readouterr()
    assert script.main(common + ["--inits", "0-3", "--tabulate-only"]) == 0
    assert script.ran == []
    out = capsys.readouterr().out
    # inits 0 and 2 succeed in the fake: 50%, failed [1, 3]; 8 episodes from the records
    assert "| libero_object | 1 | task1 | 4 | 50% | 101 | 102 | 280 | [1, 3] |" in out
    assert "8 episodes tabulated" in out


def test_records_of_another_dart_noise_are_kept_apart(script, tmp_path, capsys):
    records = tmp_path / "records.jsonl"
    common = ["--suite", "libero_object", "--tasks", "1", "--inits", "0-1", "--workers", "1", "--records", str(records)]
    assert script.main(common + ["--dart-noise", "0"]) == 0
    script.ran.clear()
    assert script.main(common + ["--dart-noise", "0.1"]) == 0  # the clean records do not count as done
    assert script.ran == [("libero_object", 1, [0, 1])]
    noise = sorted(json.loads(line)["dart_noise_std"] for line in records.read_text().splitlines())
    assert noise == [0.0, 0.0, 0.1, 0.1]
    capsys.readouterr()
    assert script.main(common + ["--dart-noise", "0.1", "--tabulate-only"]) == 0
    assert "2 episodes tabulated" in capsys.readouterr().out  # only the noisy ones


def test_overlay_replaces_the_episodes_it_holds(script, tmp_path, capsys):
    base, later, merged = tmp_path / "base.jsonl", tmp_path / "later.jsonl", tmp_path / "merged.jsonl"
    common = ["--suite", "libero_object", "--tasks", "1,3", "--inits", "0-1", "--workers", "1"]
    assert script.main(common + ["--records", str(base)]) == 0
    rerun = [json.loads(line) for line in base.read_text().splitlines() if json.loads(line)["task"] == 3]
    for r in rerun:
        r["success"], r["length"] = True, 7  # task 3 re-run after a change: both init states solved
    later.write_text("".join(json.dumps(r) + "\n" for r in rerun))
    capsys.readouterr()
    assert script.main(common + ["--records", str(base), "--tabulate-only", "--overlay", str(later),
                                 "--merged-records", str(merged)]) == 0
    out = capsys.readouterr().out
    assert "| libero_object | 1 | task1 | 2 | 50% |" in out and "| libero_object | 3 | task3 | 2 | 100% | 7 |" in out
    assert f"4 episodes tabulated from {base} + {later}" in out and "episodes in" not in out
    rows = [json.loads(line) for line in merged.read_text().splitlines()]
    assert sorted((r["task"], r["init_state"], r["length"]) for r in rows) == [(1, 0, 100), (1, 1, 101), (3, 0, 7), (3, 1, 7)]
    with pytest.raises(SystemExit):
        script.main(common + ["--records", str(base), "--overlay", str(later)])  # runs nothing: needs --tabulate-only
    with pytest.raises(SystemExit):
        script.main(common + ["--records", str(base), "--tabulate-only", "--overlay", str(tmp_path / "missing.jsonl")])


def test_tabulate_only_needs_records(script):
    with pytest.raises(SystemExit):
        script.main(["--suite", "libero_object", "--tabulate-only"])


def test_long_failed_lists_are_counted(script):
    assert script.failed_cell([]) == ""
    assert script.failed_cell([1, 2]) == "[1, 2]"
    assert script.failed_cell(list(range(11))) == "11 inits"


def _records(module, outcomes: dict[tuple[int, int], bool], noise: float = 0.0):
    return [module.EpisodeRecord("libero_goal", task, f"task{task}", init, ok, 100, 90, 0.0, "Fake", noise)
            for (task, init), ok in outcomes.items()]


def test_compare_pairs_episodes_and_names_what_changed(monkeypatch):
    success = load_benchmark("expert_success", monkeypatch)
    compare = load_benchmark("expert_compare", monkeypatch)
    before = _records(success, {(3, 0): False, (3, 1): True, (3, 2): False, (5, 0): True, (5, 9): True})
    after = _records(success, {(3, 0): True, (3, 1): False, (3, 2): True, (5, 0): True, (8, 0): True})
    rows = compare.compare(before, after)
    by_task = {r["task"]: r for r in rows}
    assert set(by_task) == {3, 5, None}  # task 8 and init 9 of task 5 are not in both: not paired
    assert (by_task[3]["before"], by_task[3]["after"], by_task[3]["fixed"], by_task[3]["broke"]) == (1, 2, [0, 2], [1])
    assert by_task[3]["diff"]["diff"] == pytest.approx(1 / 3)
    assert (by_task[5]["n"], by_task[5]["fixed"], by_task[5]["broke"]) == (1, [], [])
    assert (by_task[None]["n"], by_task[None]["before"], by_task[None]["after"]) == (4, 2, 3)
    table = compare.markdown(rows)
    assert "| libero_goal | 3 | 3 | 1/3 [" in table and "no episode changed" in table  # task 5's one pair
    # same outcome, another length: the change acted on the episode, and the table says so
    longer = [success.EpisodeRecord(**{**vars(r), "length": 130}) if (r.task, r.init_state) == (5, 0) else r
              for r in after]
    rows = compare.compare(before, longer)
    assert {r["task"]: r["lengths_changed"] for r in rows} == {3: 0, 5: 1, None: 1}
    assert "no success changed; 1 lengths did" in compare.markdown(rows)
    assert "Unpaired episodes left out: 1 before, 1 after." in table


def test_compare_refuses_mixed_noise_duplicates_and_nothing_in_common(monkeypatch):
    success = load_benchmark("expert_success", monkeypatch)
    compare = load_benchmark("expert_compare", monkeypatch)
    clean, noisy = _records(success, {(3, 0): True}), _records(success, {(3, 0): False}, noise=0.1)
    with pytest.raises(SystemExit, match="DART noise"):
        compare.compare(clean, noisy)
    rows = compare.compare(clean + noisy, clean, dart_noise_std=0.0)  # one level picked out of a mixed file
    assert (rows[0]["before"], rows[0]["after"]) == (1, 1)
    with pytest.raises(SystemExit, match="twice"):
        compare.compare(clean + clean, clean)
    with pytest.raises(SystemExit, match="in common"):
        compare.compare(clean, _records(success, {(5, 0): True}))
