"""``uniad info`` and ``uniad train`` argument handling (the trainer itself is the lead's)."""

from __future__ import annotations

import json

import pytest

from uniad.cli import main
from uniad.model.flops import MODULES

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _info_json(capsys, name: str) -> dict:
    assert main(["info", "--config", name, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_info_json_nano(capsys):
    info = _info_json(capsys, "nano")
    assert info["config"] == "nano"
    assert tuple(info["modules"]) == MODULES
    # the eight modules partition the model's parameters
    assert sum(m["params"] for m in info["modules"].values()) == info["total_params"]
    for name, m in info["modules"].items():
        assert m["params"] > 0 and m["gflops"] > 0, name

    from uniad.model.config import nano
    from uniad.model.uniad import build_uniad

    model = build_uniad(nano())
    assert info["total_params"] == sum(p.numel() for p in model.parameters())


def test_info_base_is_the_paper_sized_model(capsys):
    info = _info_json(capsys, "base")
    assert 110e6 < info["total_params"] < 130e6  # paper: about 125 M (without DCN offsets here)
    m = info["modules"]
    # ResNet-101 on six 928 x 1600 images dominates the compute
    assert m["backbone"]["gflops"] > max(v["gflops"] for k, v in m.items() if k != "backbone")
    assert m["backbone"]["params"] > 40e6


def test_info_text_and_unknown_config(capsys):
    assert main(["info", "--config", "nano"]) == 0
    out = capsys.readouterr().out
    assert "backbone" in out and "planner" in out
    assert main(["info", "--config", "huge"]) == 2
    assert "unknown config 'huge'" in capsys.readouterr().err


def _train_parser():
    from uniad.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sub.choices["train"]


def test_train_flags_reach_the_trainer(monkeypatch, tmp_path):
    import uniad.model.train as train

    seen = {}

    def fake_run_training(args):
        seen["settings"] = train._settings_from_args(args)
        seen["resume"] = args.resume
        return 0

    monkeypatch.setattr(train, "run_training", fake_run_training)
    argv = ["train", "--config", "nano", "--data", str(tmp_path), "--out", str(tmp_path / "o")]
    assert main([*argv, "--steps", "5", "--steps2", "3", "--stage", "2", "--minutes", "1.5"]) == 0
    s = seen["settings"]
    assert (s.steps1, s.steps2, s.stage, s.minutes, s.config) == (5, 3, "2", 1.5, "nano")
    assert seen["resume"] is False
    assert main([*argv, "--resume", "--seed", "4", "--threads", "1", "--stop-after", "2"]) == 0
    s = seen["settings"]
    assert seen["resume"] is True and (s.seed, s.threads, s.stage) == (4, 1, "both")
    assert s.stop_after == 2
    # every trainer setting has a flag
    parsed = {a.dest for a in _train_parser()._actions}
    assert set(vars(s)) <= parsed
    with pytest.raises(SystemExit):
        main([*argv, "--stage", "3"])
