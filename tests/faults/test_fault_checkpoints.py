"""Case 1: a crafted training checkpoint must not run code (``torch.load(weights_only=True)``)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch

from semloc.cli import main

pytestmark = pytest.mark.faults


class _TouchOnLoad:
    """Unpickling this calls ``Path.touch(marker)``: the shape of any code-execution payload."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _evil_checkpoint(path: Path, marker: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": _TouchOnLoad(marker), "optimizer": {}, "step": 0, "config": {}}, path)
    return path


def test_the_crafted_checkpoint_is_a_real_payload(tmp_path):
    """Control: loaded the old way (weights_only=False) the file does run its code."""
    marker = tmp_path / "control-marker"
    evil = _evil_checkpoint(tmp_path / "control.pt", marker)
    torch.load(evil, weights_only=False)  # the unsafe load semloc used to do
    assert marker.exists()


def _refused(caplog, argv: list[str], marker: Path, name: str) -> None:
    with caplog.at_level(logging.ERROR, logger="semloc"):
        rc = main(argv)
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert rc == 2
    assert len(errors) == 1 and "\n" not in errors[0], errors
    assert name in errors[0] and "cannot read training checkpoint" in errors[0], errors
    assert not marker.exists(), "the checkpoint's code ran"


def test_magicpoint_resume_refuses_a_crafted_checkpoint(tmp_path, caplog):
    marker = tmp_path / "marker"
    out = tmp_path / "mp"
    _evil_checkpoint(out / "checkpoint.pt", marker)
    argv = ["train", "magicpoint", "--set", f"output={out}", "--set", "steps=1", "--set", "val_size=1"]
    _refused(caplog, argv, marker, str(out / "checkpoint.pt"))


def test_superpoint_resume_refuses_a_crafted_checkpoint(tmp_path, caplog):
    marker = tmp_path / "marker"
    out = tmp_path / "sp"
    _evil_checkpoint(out / "checkpoint.pt", marker)
    argv = ["train", "superpoint", "--set", f"output={out}", "--set", f"pseudo_labels={tmp_path / 'none.h5'}"]
    _refused(caplog, argv, marker, str(out / "checkpoint.pt"))


def test_superpoint_init_refuses_a_crafted_checkpoint(tmp_path, caplog):
    marker = tmp_path / "marker"
    init = _evil_checkpoint(tmp_path / "mp" / "checkpoint.pt", marker)
    argv = [
        "train",
        "superpoint",
        "--set",
        f"output={tmp_path / 'sp'}",
        "--set",
        f"init={init}",
        "--set",
        f"pseudo_labels={tmp_path / 'none.h5'}",
    ]
    _refused(caplog, argv, marker, str(init))


def test_a_real_checkpoint_still_resumes(tmp_path):
    """The safe format keeps everything a resume needs (optimizer state, config)."""
    from semloc.training.common import load_training_state, save_training_state

    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    net(torch.ones(1, 3)).sum().backward()
    opt.step()
    save_training_state(
        tmp_path / "c.pt",
        {
            "model": net.state_dict(),
            "optimizer": opt.state_dict(),
            "step": 7,
            "config": {"lr": 0.1, "shapes": {"h": 48}},
        },
    )
    state = load_training_state(tmp_path / "c.pt")
    assert state["step"] == 7 and state["config"] == {"lr": 0.1, "shapes": {"h": 48}}
    again = torch.optim.Adam(net.parameters(), lr=0.1)
    again.load_state_dict(state["optimizer"])
    assert torch.equal(again.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
