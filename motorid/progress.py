"""The progress display of a run: a rich progress bar over the experiments, on stderr."""

from __future__ import annotations

from typing import Any

from motorid.sink import ExperimentRecord, LiveEstimate, RunContext, SinkBase
from motorid.transport.base import ExperimentStats

__all__ = ["ProgressBar"]


class ProgressBar(SinkBase):
    """Runner :class:`~motorid.sink.Sink`: experiments done, time left and the mean θ so far.

    Parameters
    ----------
    console : rich.console.Console, optional
        Where to draw (default: a console on stderr).
    """

    def __init__(self, console: Any = None) -> None:
        self.console = console
        self.progress: Any = None
        self.task: Any = None

    def start(self, ctx: RunContext) -> None:
        """Show the bar for the study's experiments."""
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TimeRemainingColumn(),
                                 TextColumn("{task.fields[est]}"),
                                 console=self.console or Console(stderr=True), transient=False)
        self.task = self.progress.add_task("experiments", total=ctx.config.experiment.experiments,
                                           est="")
        self.progress.start()

    def experiment_end(self, record: ExperimentRecord, live: LiveEstimate) -> None:
        """Advance by one experiment and show the running mean of the estimates."""
        est = ", ".join(f"{v:.3g}" for v in live.mean)
        self.progress.update(self.task, advance=1, est=f"mean θ [{est}]" if live.n else "")

    def finish(self, result: Any) -> None:
        """Stop drawing."""
        self._stop()

    def abort(self, reason: str, partial: ExperimentStats | None) -> None:
        """Stop drawing."""
        self._stop()

    def _stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None
