"""structlog set-up for ``ambd``, done once in the entry point (:func:`configure`).

One pipeline of small processors for our own loggers *and* the stdlib ones (python-can's
``can``, pyserial's ``serial``, anything using :mod:`logging`), bridged through
``structlog.stdlib.ProcessorFormatter``:

    merge contextvars → add logger name → add level → ISO timestamp (UTC) → stack/exc info
    → render: JSON lines (stdout is not a terminal: journald, pipes) or the console renderer
    (stdout is a terminal)

The hard loop never logs; its events reach the log through the supervisor (rate-limited:
:class:`RateLimiter`).  Nothing here is RT-safe.
"""

from __future__ import annotations

import logging
import sys
import time

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
           "error": logging.ERROR}
STDLIB_BRIDGED = ("can", "serial", "asyncio", "numba", "py.warnings")

_stream = None


def _drop_color_message(_, __, event_dict):
    event_dict.pop("color_message", None)
    return event_dict


def shared_processors() -> list:
    return [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_logger_name,
        structlog.stdlib.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
        _drop_color_message,
    ]


def configure(fmt: str = "auto", level: str = "info", stream=None) -> str:
    """Configure structlog and the stdlib root logger once.  ``fmt``: ``auto`` (JSON unless
    ``stream`` is a terminal), ``json`` or ``console``.  Returns the format used.  Calling it
    again reconfigures (a SIGHUP may change the level); without ``stream`` it keeps the
    stream of the previous call (stderr under ``--summary-json``)."""
    global _stream
    if stream is None:          # a reconfiguration (SIGHUP) keeps the stream chosen at start
        stream = _stream if _stream is not None else sys.stdout
    _stream = stream
    if fmt == "auto":
        fmt = "console" if getattr(stream, "isatty", lambda: False)() else "json"
    if fmt not in ("json", "console"):
        raise ValueError(f"log format {fmt!r}: expected auto, json or console")
    lvl = _LEVELS.get(level)
    if lvl is None:
        raise ValueError(f"log level {level!r}: expected one of {', '.join(_LEVELS)}")
    if fmt == "json":
        renderer = structlog.processors.JSONRenderer()
        final = [structlog.processors.dict_tracebacks, renderer]
    else:
        final = [structlog.dev.ConsoleRenderer(colors=getattr(stream, "isatty", lambda: False)())]
    shared = shared_processors()
    structlog.configure(
        processors=shared + [structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )
    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=shared,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta] + final,
    )
    handler = logging.StreamHandler(stream)
    handler.setFormatter(formatter)
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_ambd", False):
            root.removeHandler(h)
    handler._ambd = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(lvl)
    for name in STDLIB_BRIDGED:       # they propagate to the root handler: same pipeline
        lg = logging.getLogger(name)
        lg.propagate = True
    logging.getLogger("numba").setLevel(max(lvl, logging.WARNING))
    logging.captureWarnings(True)
    return fmt


class RateLimiter:
    """At most one emission per ``period`` s per key.

    ``limiter.ready("overrun")`` is True when a line may be written now, else False; it keeps
    no count of the calls it turned down.  The caller's own counters say what happened in
    between: the supervisor writes one summary line from them (e.g. the overruns of the last
    second, from the loop's shm counters)."""

    def __init__(self, period: float = 1.0):
        self.period = period
        self._last: dict[str, float] = {}

    def ready(self, key: str, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        last = self._last.get(key)
        if last is None or now - last >= self.period:
            self._last[key] = now
            return True
        return False
