"""The trainer: runs both stages, logs, and resumes exactly (model, optimizer, RNG, data position)."""

from __future__ import annotations

import argparse
import json

import pytest
import torch

from uniad.model.train import run_training

#: One frame cache for every run of this module (``uniad train --cache-dir``; keyed by dataroot
#: and grids, so the runs share it): each run would otherwise recompute the same frames.
_CACHE: dict[str, str] = {}


@pytest.fixture(scope="module", autouse=True)
def _shared_frame_cache(tmp_path_factory):
    _CACHE["dir"] = str(tmp_path_factory.mktemp("train_frame_cache"))
    yield
    _CACHE.clear()


def _args(data, out, **kw) -> argparse.Namespace:
    base = dict(
        config="nano",
        data=str(data),
        out=str(out),
        stage="both",
        steps1=2,
        steps2=2,
        threads=1,
        seed=3,
        warmup_steps=1,
        ckpt_minutes=60.0,
        resume=False,
        stop_after=0,
        cache_dir=_CACHE.get("dir"),
    )
    base.update(kw)
    return argparse.Namespace(**base)


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


@pytest.fixture(scope="module")
def stage1_run(small_world, tmp_path_factory):
    """Out dir of one 2-step stage-1 run (seed 3), shared by the tests that start from one
    (read only: they warm-start from its ``final.pt`` into their own out dirs)."""
    first = tmp_path_factory.mktemp("stage1") / "s1"
    assert run_training(_args(small_world, first, stage="1")) == 0
    return first


def _stage2_after_stage1(data, first, tmp_path, **flags):
    """A stage-2 run warm-started from the stage-1 run ``first`` with ``flags``: both out dirs."""
    second = tmp_path / "s2"
    assert run_training(_args(data, second, stage="2", init=str(first / "final.pt"), **flags)) == 0
    return first, second


def _changed_modules(before_path, after_path) -> set[str]:
    """Top-level modules with a tensor that differs between two checkpoints."""
    before, after = _weights(before_path), _weights(after_path)
    return {k.split(".")[0] for k in after if k in before and not torch.equal(before[k], after[k])}


#: the runtime-lifecycle training flags (``uniad train --birth-score`` ...): a resumed run must
#: keep them from its checkpoint when the resuming command does not repeat them
#: (streaming training also carries the track slots from clip to clip: a resume must restore them)
LIFECYCLE = dict(
    birth_score=0.4, active_dist=2.0, background_dist=2.0, false_births=0.01, stream=True
)


@pytest.mark.parametrize("flags", [{}, LIFECYCLE], ids=["default", "lifecycle_stream"])
def test_resume_is_exact(small_world, tmp_path, flags):
    straight = tmp_path / "straight"
    assert run_training(_args(small_world, straight, **flags)) == 0
    rows = [json.loads(x) for x in (straight / "log.jsonl").read_text().splitlines()]
    assert [(r["stage"], r["step"]) for r in rows] == [(1, 1), (1, 2), (2, 1), (2, 2)]
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in rows)
    assert (straight / "loss_curves.png").stat().st_size > 1000

    # stop in the middle of stage 2, then continue from latest.pt in a new invocation
    split = tmp_path / "split"
    assert run_training(_args(small_world, split, stop_after=3, **flags)) == 0
    assert not (split / "final.pt").exists()
    assert run_training(_args(small_world, split, resume=True)) == 0  # flags from the checkpoint

    a, b = _weights(straight / "final.pt"), _weights(split / "final.pt")
    assert a.keys() == b.keys()
    diff = [k for k in a if not torch.equal(a[k], b[k])]
    assert not diff, f"resumed run differs in {diff[:5]}"
    # and training changed the weights at all (the comparison above is not vacuous)
    init = _weights(split / "stage1.pt")
    assert any(not torch.equal(init[k], a[k]) for k in a if a[k].is_floating_point())


def test_warm_start_loads_same_shape_tensors_grows_query_sets_and_names_the_rest(tmp_path, capsys):
    import pytest

    from uniad.model.checkpoint import save_checkpoint
    from uniad.model.config import nano
    from uniad.model.train import _warm_start
    from uniad.model.uniad import build_uniad

    torch.manual_seed(0)
    old_cfg = nano()
    old_cfg.track.query_init = "learned"  # no heatmap branch in the old model
    old_cfg.map.num_thing_queries = nano().map.num_thing_queries - 8  # a smaller query set
    old = build_uniad(old_cfg)
    save_checkpoint(tmp_path / "old.pt", old, old_cfg)
    torch.manual_seed(1)
    new = build_uniad(nano())
    before = {k: v.clone() for k, v in new.state_dict().items()}
    rep = _warm_start(new, tmp_path / "old.pt")
    state = new.state_dict()
    old_state = old.state_dict()
    assert any(k.startswith("track_head.heatmap_branch") for k in rep["skipped"])
    key = "seg_head.query_embedding.weight"
    assert rep["resized"] == [key], rep["resized"]
    n = old_state[key].shape[0]
    assert torch.equal(state[key][:n], old_state[key])  # the rows both have come from the old
    assert torch.equal(state[key][n:], before[key][n:])  # the new rows keep their init
    for k in rep["loaded"]:
        assert torch.equal(state[k], old_state[k])
    for k in rep["skipped"]:
        assert torch.equal(state[k], before[k])
    assert len(rep["loaded"]) > 0.9 * len(state)
    assert "kept the initialisation" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="does not exist"):
        _warm_start(new, tmp_path / "missing.pt")


def test_plan_only_stage2_trains_the_planner_alone(small_world, stage1_run, tmp_path):
    first, ab = _stage2_after_stage1(small_world, stage1_run, tmp_path, plan_only=True)
    blob = torch.load(ab / "final.pt", map_location="cpu", weights_only=False)
    assert blob["config"]["planner"]["plan_only"] is True
    rows = [json.loads(x) for x in (ab / "log.jsonl").read_text().splitlines()]
    terms = {k for r in rows for k in r} - {"stage", "step", "epoch", "lr", "grad_norm"}
    terms -= {"step_s", "time_s", "loss"}
    assert terms and all(k.startswith("plan_") for k in terms), sorted(terms)
    changed = _changed_modules(first / "final.pt", ab / "final.pt")
    assert changed == {"planning_head"}, changed
    assert "planning_head.plan_only_mode_queries" in blob["model"]


def test_warm_start_keeps_the_motion_anchors_its_motion_head_was_trained_with(
    small_world, stage1_run, tmp_path
):
    first = stage1_run  # seed 3
    anchors = _weights(first / "final.pt")["motion_head.kmeans_anchors"]
    assert anchors.abs().sum() > 0
    # a fresh run with another seed clusters otherwise (so the check below can fail)
    fresh = tmp_path / "fresh"
    assert run_training(_args(small_world, fresh, stage="1", steps1=1, seed=4)) == 0
    assert not torch.equal(_weights(fresh / "final.pt")["motion_head.kmeans_anchors"], anchors)
    # warm-started with that seed, the init's anchors stay (a stage-1 run does not retrain the
    # motion head that learned its modes from them)
    warm = tmp_path / "warm"
    args = _args(small_world, warm, stage="1", steps1=1, seed=4, init=str(first / "final.pt"))
    assert run_training(args) == 0
    assert torch.equal(_weights(warm / "final.pt")["motion_head.kmeans_anchors"], anchors)


def test_freeze_track_stage2_leaves_tracking_and_map_as_stage1_made_them(
    small_world, stage1_run, tmp_path
):
    first, second = _stage2_after_stage1(small_world, stage1_run, tmp_path, freeze_track=True)
    changed = _changed_modules(first / "final.pt", second / "final.pt")
    assert changed == {"motion_head", "occ_head", "planning_head"}, changed
    # a stage-2-only log plots one panel, not an empty stage-1 one beside it (two: 1170 px)
    import cv2

    assert cv2.imread(str(second / "loss_curves.png")).shape[1] < 800
