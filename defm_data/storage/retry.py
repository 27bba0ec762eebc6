"""Retries of transient storage errors: exponential backoff with full jitter, bounded, counted.

Transient: HTTP 5xx and 429, S3 ``SlowDown``/``Throttling``/``RequestTimeout``/``InternalError``, timeouts,
connection resets and dropped connections. Anything else (a missing object, a refused credential, a bad request)
fails at once. The policy: up to ``attempts`` tries; before try ``i + 1`` sleep ``uniform(0, min(cap, base·2^i))``
(AWS's "full jitter", which spreads the retries of many workers hitting one throttled prefix). The default
(6 tries, base 0.2 s, cap 10 s) gives up after at most ~6 s of sleeping; ``DEFM_STORAGE_RETRIES`` sets the tries.
The SDKs' own retry loops are switched off (fs.py) so that every retry happens, and is counted, here.

Every call also has a **deadline**, a bound on its whole time, tries and sleeps included: ``deadline_s``
(``DEFM_STORAGE_DEADLINE``, default 120 s) plus one second per ``min_rate`` bytes it moves
(``DEFM_STORAGE_MIN_RATE``, default 1 MiB/s, so an 8 MiB block may take 128 s). A per-socket timeout alone lets a
server that sends one byte every 20 s hold a read for ever; the request itself stops at the deadline
(:func:`remaining` tells it how long it has: fs.py closes a direct GET's socket then and hands the SDKs the time
left as their timeout), fails with :class:`DeadlineExceeded`, and is not tried again.
"""
from __future__ import annotations

import os
import random
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable, TypeVar

T = TypeVar("T")

THROTTLE_CODES = {"SlowDown", "Throttling", "ThrottlingException", "RequestLimitExceeded", "TooManyRequests",
                  "TooManyRequestsException", "ProvisionedThroughputExceededException", "RequestThrottled",
                  "ServerBusy"}
SERVER_CODES = {"InternalError", "ServiceUnavailable", "RequestTimeout", "RequestTimeoutException",
                "OperationTimedOut", "InternalServerError", "BadGateway", "GatewayTimeout"}
CONNECTION_ERRORS = {"ServerDisconnectedError", "ClientConnectorError", "ClientOSError", "ClientPayloadError",
                     "EndpointConnectionError", "ConnectionClosedError", "IncompleteRead", "ResponseStreamingError",
                     "ProtocolError", "RemoteDisconnected", "ContentLengthError", "TransferEncodingError",
                     "BadStatusLine", "LineTooLong", "CannotSendRequest", "ResponseNotReady"}
TIMEOUT_ERRORS = {"ConnectTimeoutError", "ReadTimeoutError", "FSTimeoutError", "ServerTimeoutError",
                  "ConnectionTimeoutError", "SocketTimeoutError", "ReadTimeout", "ConnectTimeout"}
_MESSAGE_HINTS = (("SlowDown", "throttled"), ("reduce your request rate", "throttled"), ("Throttl", "throttled"),
                  ("503", "server_error"), ("Service Unavailable", "server_error"), ("InternalError", "server_error"),
                  ("500 Internal", "server_error"), ("502", "server_error"), ("504", "server_error"),
                  ("RequestTimeout", "timeout"))


class DeadlineExceeded(TimeoutError):
    """A storage call ran past its deadline (see the module docstring)."""


@dataclass(frozen=True)
class RetryPolicy:
    attempts: int = 6
    base_s: float = 0.2
    cap_s: float = 10.0
    deadline_s: float = 120.0
    min_rate: float = float(1 << 20)

    def deadline_for(self, nbytes: int = 0) -> float:
        """Seconds a call moving ``nbytes`` may take in all."""
        return self.deadline_s + max(0, nbytes) / self.min_rate

    def delay(self, attempt: int, rng: random.Random | None = None) -> float:
        """Seconds to sleep after failed try ``attempt`` (0-based): full jitter over the capped exponential."""
        r = rng.random() if rng is not None else random.random()
        return r * min(self.cap_s, self.base_s * (2 ** attempt))

    @classmethod
    def from_env(cls) -> "RetryPolicy":
        kw: dict[str, float | int] = {}
        for var, field, conv, low in (("DEFM_STORAGE_RETRIES", "attempts", int, 1),
                                      ("DEFM_STORAGE_DEADLINE", "deadline_s", float, 0.001),
                                      ("DEFM_STORAGE_MIN_RATE", "min_rate", float, 1.0)):
            raw = os.environ.get(var)
            if not raw:
                continue
            try:
                value = conv(raw)
            except ValueError:
                raise ValueError(f"{var}={raw!r}: expected a number") from None
            if not value >= low:  # also refuses NaN
                raise ValueError(f"{var}={raw!r}: must be at least {low}")
            kw[field] = value
        return cls(**kw)  # type: ignore[arg-type]


class RetryStats:
    """Process-wide counts of retried errors by kind (``throttled``, ``server_error``, ``timeout``,
    ``connection``) and of operations that gave up; the stream adds them to ``stream.errors``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: Counter[str] = Counter()

    def add(self, kind: str, n: int = 1) -> None:
        with self._lock:
            self._c[kind] += n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._c)

    @property
    def retries(self) -> int:
        with self._lock:
            return sum(v for k, v in self._c.items() if k != "gave_up")


STATS = RetryStats()


def _chain(exc: BaseException, depth: int = 6):
    seen = 0
    while exc is not None and seen < depth:
        yield exc
        exc = exc.__cause__ or exc.__context__  # type: ignore[assignment]
        seen += 1


def transient_kind(exc: BaseException) -> str | None:
    """The kind of a transient error (a counter name), or None when retrying cannot help."""
    for e in _chain(exc):
        if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)):
            return None
        name = type(e).__name__
        if name in TIMEOUT_ERRORS or isinstance(e, TimeoutError):
            return "timeout"
        if name in CONNECTION_ERRORS or isinstance(e, ConnectionError):
            return "connection"
        resp = getattr(e, "response", None)
        if isinstance(resp, dict):
            code = str(resp.get("Error", {}).get("Code", ""))
            status = resp.get("ResponseMetadata", {}).get("HTTPStatusCode")
            if code in THROTTLE_CODES or status == 429:
                return "throttled"
            if code in SERVER_CODES or (isinstance(status, int) and status >= 500):
                return "server_error"
            if code or status:
                return None  # a definite answer from the service (403, 404, 400...)
        status = getattr(e, "status", None)
        if getattr(e, "code", None) in THROTTLE_CODES:
            return "throttled"
        if isinstance(status, int) and 100 <= status < 600:
            if status == 429:
                return "throttled"
            if status >= 500:
                return "server_error"
            return None
    text = " ".join(str(e) for e in _chain(exc))
    for hint, kind in _MESSAGE_HINTS:
        if hint in text:
            return kind
    return None


_local = threading.local()


def remaining() -> float | None:
    """Seconds left before the deadline of the storage call running in this thread (None outside one)."""
    deadline = getattr(_local, "deadline", None)
    return None if deadline is None else deadline - time.monotonic()


def call(fn: Callable[[], T], *, policy: RetryPolicy | None = None, stats: RetryStats = STATS,
         sleep: Callable[[float], None] = time.sleep, nbytes: int = 0) -> T:
    """``fn()``, retried on transient errors within the deadline of a call moving ``nbytes``; the last error
    propagates (the caller words the message), a :class:`DeadlineExceeded` once the deadline has passed."""
    policy = policy or DEFAULT_POLICY
    outer = getattr(_local, "deadline", None)
    deadline = time.monotonic() + policy.deadline_for(nbytes)
    _local.deadline = deadline if outer is None else min(outer, deadline)  # a call inside a call keeps the earlier
    try:
        for attempt in range(policy.attempts):
            try:
                return fn()
            except Exception as e:  # noqa: BLE001 - classified just below
                kind = transient_kind(e)
                if kind is None:
                    raise
                left = _local.deadline - time.monotonic()
                if attempt == policy.attempts - 1 or left <= 0:
                    stats.add("gave_up")
                    if left <= 0 and not isinstance(e, DeadlineExceeded):
                        raise DeadlineExceeded(f"no answer within the deadline ({e})") from e
                    raise
                stats.add(kind)
                sleep(min(policy.delay(attempt), left))
        raise AssertionError("unreachable")
    finally:
        _local.deadline = outer


DEFAULT_POLICY = RetryPolicy.from_env()
