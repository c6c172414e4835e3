"""The assembled network (model/uniad.py): the official module names, the training stages'
``requires_grad``, the config checks of ``build_uniad``."""

from __future__ import annotations

import pytest

from uniad.model.config import nano
from uniad.model.losses.track_loss import TrackLoss
from uniad.model.uniad import STAGE1_MODULES, STAGE2_FROZEN, STAGE2_ONLY, build_uniad

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def model():
    return build_uniad(nano())


def _trainable(model) -> set[str]:
    return {n for n, m in model.named_children() if any(p.requires_grad for p in m.parameters())}


def test_the_network_has_the_official_modules_and_only_the_track_criterion(model):
    names = [n for n, _ in model.named_children()]
    assert names == [*STAGE1_MODULES, *STAGE2_ONLY, "criterion"]
    assert isinstance(model.criterion, TrackLoss)
    # the criterion's only tensor is the official ``criterion.code_weights``
    assert [k for k in model.state_dict() if k.startswith("criterion.")] == [
        "criterion.code_weights"
    ]


def test_freeze_for_stage_sets_what_each_stage_trains(model):
    with_params = {n for n, m in model.named_children() if any(True for _ in m.parameters())}
    model.freeze_for_stage(1)
    assert _trainable(model) == with_params - set(STAGE2_ONLY)
    model.freeze_for_stage(2)
    assert _trainable(model) == with_params - set(STAGE2_FROZEN)
    model.freeze_for_stage(2, freeze_track=True)
    assert _trainable(model) == set(STAGE2_ONLY)
    with pytest.raises(ValueError, match="stage must be 1 or 2"):
        model.freeze_for_stage(0)


def test_max_agents_must_be_the_track_capacity():
    bad = nano()
    bad.motion.max_agents = bad.track.track_capacity + 1
    with pytest.raises(ValueError, match="max_agents"):
        build_uniad(bad)
