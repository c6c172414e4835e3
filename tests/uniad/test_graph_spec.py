"""The config-dict rules that the model and the runtime share (uniad.graph_spec)."""

from __future__ import annotations

from uniad.graph_spec import velocity_update


def test_velocity_update_is_read_from_the_track_section_and_off_when_missing() -> None:
    assert velocity_update({"velocity_update": True, "num_det_queries": 96})
    assert not velocity_update({"velocity_update": False})
    # a config stored before the option existed: the model was trained without the step
    assert not velocity_update({"num_det_queries": 96})
