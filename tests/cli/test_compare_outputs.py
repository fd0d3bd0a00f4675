"""scripts/compare_outputs.py: equal science passes, bookkeeping is ignored, any value change is named."""

from __future__ import annotations

import json

import h5py
import numpy as np
import torch

from tests.factories import load_benchmark

compare = load_benchmark("compare_outputs", folder="scripts")


def write_tree(root, *, loss=0.5, wall=1.0, weight=0.25, train=None):
    (root / "run").mkdir(parents=True)
    config = {"train": train or {"lr": 1e-4, "ewc_lambda": 5e4, "ewc_gamma": 0.9, "packnet_prune_ratio": 0.75,
                                 "packnet_post_prune_epochs": None},
              "policy": {}, "review": {}}
    (root / "run" / "result.json").write_text(json.dumps({"loss": loss, "wall_s": wall, "path": str(root / "x"),
                                                          "config": config}))
    np.savez(root / "run" / "arrays.npz", w=np.array([weight, 1.0]))
    torch.save({"w": torch.tensor([weight])}, root / "run" / "ckpt.pt")
    with h5py.File(root / "run" / "demo.hdf5", "w") as f:
        f.create_dataset("data/actions", data=np.array([[weight]]))
        f["data"].attrs["created_at"] = str(wall)


def test_equal_trees_compare_equal_whatever_their_timings_and_roots(tmp_path):
    write_tree(tmp_path / "a", wall=1.0)
    write_tree(tmp_path / "b", wall=2.0)
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0


def test_a_config_of_the_flat_layout_compares_by_its_values(tmp_path):
    write_tree(tmp_path / "a")
    new = {"lr": 1e-4}
    write_tree(tmp_path / "b", train=new)
    data = json.loads((tmp_path / "b" / "run" / "result.json").read_text())
    data["config"]["algorithms"] = {"ewc": {"lambda_": 5e4, "gamma": 0.9},
                                    "packnet": {"prune_ratio": 0.75, "post_prune_epochs": None}}
    (tmp_path / "b" / "run" / "result.json").write_text(json.dumps(data))
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0


def test_any_changed_value_is_a_difference(tmp_path, capsys):
    write_tree(tmp_path / "a")
    write_tree(tmp_path / "b", weight=0.25 + 1e-6)  # float32 in the checkpoint still tells it apart
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    out = capsys.readouterr().out
    for name in ("arrays.npz", "ckpt.pt", "demo.hdf5"):
        assert f"DIFF run/{name}" in out
    assert "3 differences" in out
