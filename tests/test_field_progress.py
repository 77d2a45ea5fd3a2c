"""Field training's progress and checkpoints: a checkpoint every so many seconds as well
as steps, plain progress lines when stderr is no terminal, a resume that says so and
counts only its own steps, and checkpoint files that a kill never leaves half written.

A fake clock that ticks one second per reading stands for the steps (Progress reads the
clock once per step), so the intervals are exact and nothing sleeps."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
import torch

from pipeline.field.progress import Progress
from pipeline.field.train import train_field
from pipeline.io.field import load_checkpoint, save_checkpoint
from tests.test_field_core import loose_hull, small_params, sphere_views, unit_from_world

STEPS = 12
LINE = re.compile(r"^field: step (\d+)/(\d+)  loss (\S+)  PSNR (\S+) dB  (\S+) s/step  ETA (\S+)$")


class Killed(Exception):
    pass


def ticking(dt: float = 1.0):
    t = [-dt]

    def clock() -> float:
        t[0] += dt
        return t[0]

    return clock


@pytest.fixture(scope="module")
def views():
    return sphere_views(n=8, w=48, h=36)


def _train(views, **kw):
    kw = {"occupancy_init": loose_hull(), "progress": False, "clock": ticking(), **kw}
    return train_field(views, unit_from_world(), small_params(steps=STEPS), **kw)


@pytest.fixture(scope="module")
def full(views):
    return _train(views)


@pytest.fixture(scope="module")
def killed_state(views) -> dict:
    """The state of the first checkpoint, by time (5 s) long before the step interval,
    as the stage's file holds it; the run is killed right after it."""
    saved = {}

    def kill(state: dict) -> None:
        buf = io.BytesIO()
        torch.save(state, buf)
        saved["state"] = torch.load(io.BytesIO(buf.getvalue()), weights_only=False)
        raise Killed

    with pytest.raises(Killed):
        _train(views, checkpoint_every=1000, checkpoint_every_s=5, on_checkpoint=kill)
    return saved["state"]


def _lines(err: str) -> list[tuple]:
    return [m.groups() for m in map(LINE.match, err.splitlines()) if m]


@pytest.mark.parametrize(("every", "every_s", "expected"),
                         [(0, 5, [5, 10]), (4, 100, [4, 8, 12]), (7, 5, [5, 7, 12])])  # fmt: skip
def test_checkpoints_by_time_or_steps_whichever_first(views, every, every_s, expected):
    steps = []
    _train(views, checkpoint_every=every, checkpoint_every_s=every_s,
           on_checkpoint=lambda s: steps.append(s["step"]))  # fmt: skip
    assert steps == expected  # (7, 5): a checkpoint by steps restarts the clock


def test_no_checkpoint_by_time_when_off(views):
    steps = []
    _train(views, checkpoint_every_s=0, on_checkpoint=lambda s: steps.append(s["step"]))
    assert steps == []


def test_plain_progress_lines_when_not_a_terminal(views, capsys):
    _train(views, progress=True, progress_every_s=3)
    lines = _lines(capsys.readouterr().err)  # captured stderr is no terminal
    assert [int(g[0]) for g in lines] == [3, 6, 9, 12]
    assert all(int(g[1]) == STEPS for g in lines)
    assert all(np.isfinite(float(g[2])) and np.isfinite(float(g[3])) for g in lines)
    assert [float(g[4]) for g in lines] == [1.0] * 4  # one tick per step
    assert [g[5] for g in lines] == ["9s", "6s", "3s", "0s"]


def test_resume_says_so_and_counts_only_its_own_steps(views, full, killed_state, capsys):
    assert killed_state["step"] == 5
    res = _train(views, resume=killed_state, progress=True, progress_every_s=3)
    err = capsys.readouterr().err
    assert f"field: resumed from step 5 (of {STEPS})" in err.splitlines()
    lines = _lines(err)
    assert [int(g[0]) for g in lines] == [8, 11]
    assert [float(g[4]) for g in lines] == [1.0, 1.0]  # not 3 s over 8 steps
    assert [g[5] for g in lines] == ["4s", "1s"]
    assert (res.resumed_from_step, res.steps_run, res.s_per_step) == (5, STEPS - 5, 1.0)
    assert full.resumed_from_step is None and full.steps_run == STEPS
    new_rows = [r for r in res.log if r["step"] > 5]
    assert [r["s_per_step"] for r in new_rows] == [1.0] * len(new_rows)
    # resumed between two log rows: still the uninterrupted run's weights and log
    assert [r["loss"] for r in res.log] == [r["loss"] for r in full.log]
    a, b = full.model.state_dict(), res.model.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_progress_on_a_terminal_is_a_bar():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    p = Progress("field", 4, every_s=0, clock=ticking(), stream=out)
    for step in range(1, 5):
        p.update(step, {"loss": 0.5, "psnr": 20.0})
    p.say("resumed from step 0 (of 4)")
    p.close()
    text = out.getvalue()
    assert "4/4" in text and "field: resumed from step 0 (of 4)" in text
    assert not any(LINE.match(s) for s in re.split(r"[\r\n]", text))


def test_progress_off_prints_only_events():
    out = io.StringIO()
    p = Progress("field", 4, enabled=False, every_s=0, clock=ticking(), stream=out)
    for step in range(1, 5):
        p.update(step, {"loss": 0.5, "psnr": 20.0})
    p.say("resumed from step 0 (of 4)")
    assert out.getvalue() == "field: resumed from step 0 (of 4)\n"


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, {"step": 1})

    def killed_mid_write(obj, f, *a, **kw):
        f.write(b"half a checkpoint")
        raise KeyboardInterrupt  # a signal arrives during the write

    monkeypatch.setattr(torch, "save", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"step": 2})
    assert load_checkpoint(path) == {"step": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary left
