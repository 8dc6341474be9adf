"""The control socket: newline-delimited JSON on a Unix-domain socket, in the supervisor process.

Three parts, one concern each:

* :mod:`daemon.control.protocol` -- the requests and replies (parse and validate one line,
  encode a reply); pure, no I/O;
* :mod:`daemon.control.access` -- who may connect (peer credentials, the access rule) and
  where the socket may be bound (its directory and path checked);
* :mod:`daemon.control.server` -- :class:`ControlServer`: the asyncio server, connections,
  subscriptions, the thread pools calling the ``ControlAPI``.

The names below are this package's interface (the supervisor, the tests and bench/bench_fuzz.py
use them); the protocol and every command are documented in ``docs/operating.md``.  Nothing
here is real-time code.
"""

from daemon.control.access import authorize
from daemon.control.protocol import (COMMANDS, PROTOCOL_VERSION, Request, RequestError, encode,
                                     error_reply, ok_reply, parse_request)
from daemon.control.server import ControlServer

__all__ = ["COMMANDS", "PROTOCOL_VERSION", "ControlServer", "Request", "RequestError",
           "authorize", "encode", "error_reply", "ok_reply", "parse_request"]
