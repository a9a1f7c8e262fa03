"""Progress of a tuning run or sweep on stderr."""

from __future__ import annotations

import math
import sys


class Progress:
    """tqdm when installed, else one rewritten stderr line: evaluations done and the best cost."""

    def __init__(self, total: int, label: str, enabled: bool = True) -> None:
        self.total, self.label, self.enabled, self.n = total, label, enabled, 0
        self.best = math.inf
        self._bar = None
        if enabled:
            try:  # optional dependency
                from tqdm import tqdm

                self._bar = tqdm(total=total, desc=label, file=sys.stderr)
            except ImportError:
                pass

    def update(self) -> None:
        self.n += 1
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(1)
        else:
            best = f"{self.best:.4g}" if math.isfinite(self.best) else "-"
            print(f"\r{self.label}: {self.n}/{self.total}  best {best}  ", end="", file=sys.stderr, flush=True)

    def set_best(self, best: float) -> None:
        self.best = best
        if self._bar is not None:
            self._bar.set_postfix(best=f"{best:.4g}")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            print(file=sys.stderr)
