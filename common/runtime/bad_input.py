"""Counting what gets dropped: every process refuses bad input (a malformed message, a wrong-shaped array) with
a ``WireError`` naming the field, counts it here, logs a bounded number of lines about it, and keeps serving."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from common.protocol.codec import WireError, _short

log = logging.getLogger(__name__)


class BadInputCounter:
    """Counts rejected inputs per reason and logs at most one line per reason per ``period_s``.

    Use: ``except WireError as err: bad.reject(err)``; the reason is the error's field (the problem varies
    with the input, the field does not). At most ``max_reasons`` distinct reasons are kept; the rest are
    counted as ``"other"``. ``counts`` (reason -> rejects) is meant for the process's status report.
    """

    def __init__(
        self,
        source: str,
        logger: logging.Logger | None = None,
        period_s: float = 10.0,
        max_reasons: int = 64,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.source = source
        self.logger = logger or log
        self.period_s = period_s
        self.max_reasons = max_reasons
        self.clock = clock
        self.counts: dict[str, int] = {}
        self._since_log: dict[str, int] = {}
        self._last_log: dict[str, float] = {}

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def reject(self, error: BaseException | str) -> bool:
        """Count one rejected input; returns whether a log line was written."""
        if isinstance(error, WireError):
            reason = error.field
        elif isinstance(error, BaseException):
            reason = type(error).__name__
        else:
            reason = str(error)
        if reason not in self.counts and len(self.counts) >= self.max_reasons:
            reason = "other"
        self.counts[reason] = self.counts.get(reason, 0) + 1
        self._since_log[reason] = self._since_log.get(reason, 0) + 1
        now = self.clock()
        last = self._last_log.get(reason)
        if last is not None and now - last < self.period_s:
            return False
        self.logger.warning(
            "%s: dropped %d bad input(s) since the last line (%s); %d for this reason so far",
            self.source, self._since_log[reason], _short(str(error), 200), self.counts[reason],
        )
        self._last_log[reason] = now
        self._since_log[reason] = 0
        return True
