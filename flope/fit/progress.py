"""How :func:`flope.fit.fit` reports as it goes: :class:`FitProgress` (silent) and
:class:`RichFitProgress` (one rich display: the fit's stage and overall ETA, the current
stage's own bar), plus :func:`stage_table`, the table printed at the end."""

from __future__ import annotations

import threading
import time
from typing import Callable, Optional


class FitProgress:
    """Reports nothing; the interface :func:`flope.fit.fit` calls."""

    def stage_started(self, name: str, index: int, count: int, planned_s: float, eta_s: float) -> None:
        """Stage ``index`` of ``count`` starts with ``planned_s`` seconds; ``eta_s``: the whole fit's."""

    def stage_finished(self, name: str, seconds: float, skipped: bool) -> None:
        """The stage ended after ``seconds`` (``skipped``: finished by an earlier run)."""

    def task(self, label: str, total: int) -> Callable[[], None]:
        """A counted step of the current stage; returns ``tick()``, called once per item."""
        return lambda: None

    def counter(self, label: str) -> Callable[[int, int], None]:
        """A counted step reporting ``(done, total)`` itself (renders)."""
        return lambda done, total: None

    def timed(self, label: str, seconds: float, status: Optional[Callable[[], str]] = None) -> None:
        """A step bounded by time (training): its bar fills over ``seconds``; ``status()`` adds text."""

    def log(self, line: str) -> None:
        """One line of text for the user."""


class RichFitProgress(FitProgress):
    """One rich ``Progress`` on ``console``: a line for the fit (stage i/n, elapsed, overall ETA by
    the budget) and a line for the current step. Use as a context manager."""

    def __init__(self, console, label: str = "fit"):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console, self.label = console, label
        self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                            TimeElapsedColumn(), TextColumn("{task.fields[eta]}"), console=console)
        self._fit = None
        self._step = None
        self._step_total = 1.0
        self._eta_end = None           # monotonic time the budget says the fit ends
        self._timed: Optional[tuple[float, float, Optional[Callable[[], str]], str]] = None
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def __enter__(self):
        return self

    def _start(self) -> None:
        """The display starts with the first stage (an argument refused before it leaves no bar)."""
        if self._fit is not None:
            return
        self.bar.__enter__()
        self._fit = self.bar.add_task(self.label, total=1, eta="")
        self._thread = threading.Thread(target=self._tick_time, name="flope-fit-progress", daemon=True)
        self._thread.start()

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        if self._fit is not None:
            self.bar.__exit__(*exc)
        return False

    def _eta_text(self) -> str:
        if self._eta_end is None:
            return ""
        left = max(0.0, self._eta_end - time.monotonic())
        return f"ETA {int(left // 3600)}:{int(left % 3600 // 60):02d}:{int(left % 60):02d}"

    def _tick_time(self) -> None:
        while not self._stop.wait(1.0):
            self.bar.update(self._fit, eta=self._eta_text())
            t = self._timed
            if t is not None and self._step is not None:
                start, seconds, status, label = t
                extra = ""
                if status is not None:
                    try:
                        extra = status()
                    except (OSError, ValueError):
                        extra = ""
                self.bar.update(self._step, completed=min(seconds, time.monotonic() - start),
                                description=f"{label} {extra}".rstrip())

    def _new_step(self, label: str, total: float) -> None:
        self._timed = None
        if self._step is not None:
            self.bar.remove_task(self._step)
        self._step_total = max(total, 1)
        self._step = self.bar.add_task(f"  {label}", total=self._step_total, eta="")

    def stage_started(self, name, index, count, planned_s, eta_s):
        self._start()
        self._eta_end = time.monotonic() + eta_s
        self.bar.update(self._fit, description=f"{self.label} {index + 1}/{count}: {name}", total=count, completed=index,
                        eta=self._eta_text())
        self._new_step(name, 1)

    def stage_finished(self, name, seconds, skipped):
        self._timed = None
        self.bar.advance(self._fit)
        if self._step is not None:
            self.bar.update(self._step, completed=self._step_total)
        self.console.print(f"{name}: {'finished earlier, skipped' if skipped else f'{seconds:.0f} s'}")

    def task(self, label, total):
        self._new_step(label, total)
        step = self._step
        return lambda: self.bar.advance(step)

    def counter(self, label):
        state = {"step": None}

        def update(done: int, total: int) -> None:
            if state["step"] is None:
                self._new_step(label, total)
                state["step"] = self._step
            self.bar.update(state["step"], completed=done, total=max(total, 1))

        return update

    def timed(self, label, seconds, status=None):
        self._new_step(label, seconds)
        self._timed = (time.monotonic(), float(seconds), status, f"  {label}")

    def log(self, line):
        self.console.print(line, markup=False, highlight=False)


def stage_table(report: dict):
    """A rich Table of a fit's report: stage, planned and actual seconds, key figure."""
    from rich.table import Table

    t = Table(title=f"flope fit -> {report['out']}")
    for col, kw in (("stage", {}), ("planned s", {"justify": "right"}), ("seconds", {"justify": "right"}),
                    ("key figure", {})):
        t.add_column(col, **kw)
    for s in report["stages"]:
        t.add_row(s["name"], f"{s['planned_s']:.0f}", f"{s['seconds']:.0f}" + (" (earlier run)" if s["skipped"] else ""),
                  s.get("key", ""))
    t.add_row("total", f"{report['budget_s']:.0f}", f"{report['seconds']:.0f}", "")
    return t
