"""Retrying a request whose worker died or whose stream is moving (docs/SCALING.md).

A cluster answers a frame once by stream and timestamp: a frame that a dead worker accepted
but did not answer is sent again, unchanged (same timestamp, same ``request_id``), and the
worker that has the stream now answers it from the store if it was processed, or runs it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

from uniad.wire import ClientError

T = TypeVar("T")

#: Error codes that mean "the same request may succeed in a moment": the stream's owner left
#: or died (``owner_unreachable``, ``unreachable``: no reply at all), two workers raced for it
#: (``conflict``), a worker is stopping or still loading, or queues are full.
RETRYABLE_CODES = frozenset(
    {
        "owner_unreachable",
        "conflict",
        "shutting_down",
        "not_ready",
        "overloaded",
        "no_reply",
        "unreachable",
    }
)


def retryable(e: ClientError) -> bool:
    """Whether the request that raised ``e`` should be sent again."""
    return e.code in RETRYABLE_CODES


def with_retry(
    call: Callable[[], T],
    retry_s: float,
    *,
    on_retry: Callable[[ClientError], None] | None = None,
    wait_s: float = 0.05,
) -> T:
    """``call()`` until it returns, a non-retryable error, or ``retry_s`` seconds have passed
    since the first failure (then the last error is raised). ``on_retry(error)`` runs before
    each new attempt (a client switches to another worker there). Waits ``wait_s`` doubling
    to 1 s between attempts (or the error's Retry-After, when shorter than what is left)."""
    deadline: float | None = None
    wait = wait_s
    while True:
        try:
            return call()
        except ClientError as e:
            if retry_s <= 0 or not retryable(e):
                raise
            now = time.monotonic()
            if deadline is None:
                deadline = now + retry_s
            if now >= deadline:
                raise
            if on_retry is not None:
                on_retry(e)
            pause = min(wait, e.retry_after or wait, max(0.0, deadline - now))
            time.sleep(pause)
            wait = min(1.0, wait * 2)
