"""Training progress and checkpoint timing, one place for both trainers.

On a terminal a tqdm bar; otherwise (logs, CI, ``dvc repro > log``, where tqdm turns
itself off) a plain line every ``every_s`` seconds: step, loss, PSNR, s/step, ETA.
A checkpoint is due every ``checkpoint_every`` steps or ``checkpoint_every_s`` seconds
of training, whichever comes first. Times and step rates count only the steps run in
this process (a resumed run does not credit itself with the steps it loaded). The
clock is read once per step, so a test's clock can stand for the steps.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

from tqdm import tqdm

__all__ = ["CHECKPOINT_EVERY_S", "PROGRESS_EVERY_S", "Progress", "run_steps"]

CHECKPOINT_EVERY_S = 30.0  # a kill loses at most this much training
PROGRESS_EVERY_S = 30.0  # the longest a non-terminal log stays silent while training


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    h, m = divmod(s // 60, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s % 60:02d}s" if m else f"{s}s"


class Progress:
    """Reports the steps of one training run and says when to checkpoint."""

    def __init__(self, desc: str, total: int, start_step: int = 0, *, enabled: bool = True,
                 every_s: float = PROGRESS_EVERY_S, checkpoint_every: int = 0,
                 checkpoint_every_s: float = 0.0, clock: Callable[[], float] = time.perf_counter,
                 stream: TextIO | None = None) -> None:  # fmt: skip
        self.desc, self.total, self.start_step = desc, total, start_step
        self.every_s, self.clock = every_s, clock
        self.checkpoint_every, self.checkpoint_every_s = checkpoint_every, checkpoint_every_s
        self.stream = stream if stream is not None else sys.stderr  # resolved late: capture
        self.step = start_step
        self.t0 = self.now = self._last_line = self._last_checkpoint = clock()
        self._lap = (self.t0, start_step)
        self.row: dict = {}
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.bar = tqdm(total=total, initial=start_step, file=self.stream, desc=desc,
                        dynamic_ncols=True) if enabled and tty else None  # fmt: skip
        self.plain = enabled and not tty

    # ------------------------------------------------------------------ numbers
    @property
    def steps_run(self) -> int:
        return self.step - self.start_step

    @property
    def elapsed_s(self) -> float:
        return self.now - self.t0

    @property
    def s_per_step(self) -> float | None:
        return self.elapsed_s / self.steps_run if self.steps_run else None

    def lap_s_per_step(self) -> float:
        """Seconds per step since the previous call (or the start): a log row's rate."""
        t, step = self._lap
        self._lap = (self.now, self.step)
        return (self.now - t) / max(self.step - step, 1)

    # ------------------------------------------------------------------ reporting
    def say(self, text: str) -> None:
        """One line, whatever ``enabled`` says (an event such as a resume)."""
        line = f"{self.desc}: {text}"
        if self.bar is not None:
            self.bar.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def update(self, step: int, row: dict) -> None:
        """After each step: ``row`` holds the step's loss and psnr."""
        self.now, self.row = self.clock(), row
        done, self.step = step - self.step, step
        if self.bar is not None:
            self.bar.update(done)
            self.bar.set_postfix(loss=f"{row['loss']:.4f}", psnr=f"{row['psnr']:.2f}",
                                 refresh=False)  # fmt: skip
        elif self.plain and self.now - self._last_line >= self.every_s:
            self._last_line = self.now
            self.say(self.line())

    def line(self) -> str:
        rate = self.s_per_step or 0.0
        eta = _duration(rate * (self.total - self.step))
        return (f"step {self.step}/{self.total}  loss {self.row['loss']:.4f}  "
                f"PSNR {self.row['psnr']:.2f} dB  {rate:.3f} s/step  ETA {eta}")  # fmt: skip

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_due(self) -> bool:
        """Whether to checkpoint after the step just reported (then call ``checkpointed``)."""
        by_steps = self.checkpoint_every > 0 and self.step % self.checkpoint_every == 0
        by_time = 0 < self.checkpoint_every_s <= self.now - self._last_checkpoint
        return by_steps or by_time

    def checkpointed(self) -> None:
        self._last_checkpoint = self.now


def run_steps(tr, prog: Progress, on_checkpoint: Callable[[dict], None] | None = None) -> None:
    """Train ``tr`` (a train.py / density_train.py trainer) from its step to the last:
    a log row every ``log_every`` steps, progress, and checkpoints when due."""
    fc = tr.cfg
    try:
        while tr.step < fc.steps:
            row = tr.train_step()
            prog.update(tr.step, row)
            if tr.step % fc.log_every == 0 or tr.step == fc.steps:
                tr.log.append({"step": tr.step, **row,
                               "lr": tr.opt.param_groups[0]["lr"],  # the step's, as scheduled
                               "levels": tr.model.encoding.n_active,
                               "time_s": round(prog.elapsed_s, 3),  # this process's
                               "s_per_step": round(prog.lap_s_per_step(), 5)})  # fmt: skip
            if on_checkpoint is not None and prog.checkpoint_due():
                on_checkpoint(tr.state())
                prog.checkpointed()
    finally:
        prog.close()
