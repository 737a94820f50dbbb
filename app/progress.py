"""The progress of a run on the terminal, one shape for `bher train` and `bher run`: a bar per
epoch counting its cycles, and the lines (epoch lines, notices) written above it."""

from __future__ import annotations

from tqdm import tqdm


class EpochProgress:
    """One bar at a time, `epoch e/E`, counting the epoch's cycles; it opens when the epoch
    starts (`open`) or at its first cycle and goes when the next epoch's opens (or at
    `close`), so an epoch line written meanwhile stays above it. With `enabled` false, or
    when stderr is no terminal, no bar is drawn (the lines still are)."""

    def __init__(self, epochs: int, n_cycles: int, enabled: bool = True) -> None:
        self.epochs, self.n_cycles, self.enabled = epochs, n_cycles, enabled
        self.epoch = 0
        self._bar: tqdm | None = None

    def open(self, epoch: int) -> tqdm:
        """The bar of `epoch` (1-based), opened at 0 cycles if it is not the one shown (a
        runner that knows an epoch starts before its first cycle ends shows it from then)."""
        if epoch != self.epoch or self._bar is None:
            self._close_bar()
            self._bar = tqdm(total=self.n_cycles, desc=f"epoch {epoch}/{self.epochs}",
                             unit="cycle", disable=None if self.enabled else True, leave=False,
                             dynamic_ncols=True)
            self.epoch = epoch
        return self._bar

    def cycle(self, epoch: int, postfix: str = "") -> None:
        """A cycle of `epoch` (1-based) is done; `postfix` goes after the count."""
        bar = self.open(epoch)
        bar.update(1)
        if postfix:
            bar.set_postfix_str(postfix)

    @staticmethod
    def write(line: str) -> None:
        """A line above the bar (an epoch line, a notice)."""
        tqdm.write(line)

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def close(self) -> None:
        self._close_bar()
