"""The control server: the JSON-lines protocol (``daemon.control.protocol``) on a Unix socket,
in the supervisor process; each request calls the ``ControlAPI`` of ``docs/architecture.md``.

:class:`ControlServer` runs an asyncio loop in its own thread.  API calls may block (``set``
waits for the hard loop's acknowledgement), so they run in small thread pools and never hold up
other clients; quick queries (status, get, version) and changes have separate pools so a slow
``identify`` cannot delay a ``status``.  Robustness: malformed or non-object JSON, unknown
commands and bad fields each get an error reply; a line longer than ``max_line`` gets an error
and the connection is closed; a client that does not read its replies within
``write_timeout`` is closed; a subscriber that stops reading has events dropped (and counted in
the next event it does get) and is closed after ``stall_timeout``; beyond ``max_clients``
connections a newcomer gets an error and is closed.

Access: the socket file gets ``mode`` and ``group`` (chmod/chown before it appears under its
name), so the kernel refuses anyone without write permission; in addition each peer's
credentials (``SO_PEERCRED``) are checked by ``daemon.control.access.authorize`` and passed to
the API as ``peer = {"uid", "gid", "pid"}``.

Owns: the connections, subscriptions and thread pools.  Imports ``daemon.control.protocol``,
``daemon.control.access``, ``daemon.errors`` and structlog (the logger only: the entry point
configures it).  Nothing here is real-time code: it never runs in, or shares a process with,
the hard loop.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import os
import socket
import stat
import threading
import time
from dataclasses import dataclass

import structlog

from daemon.control.access import (SUN_PATH_MAX, authorize, check_socket_path, peer_credentials,
                                   peer_groups, prepare_socket_dir, resolve_group)
from daemon.control.protocol import (PROTOCOL_VERSION, Request, RequestError, encode,
                                     error_reply, ok_reply, parse_request, shorten)
from daemon.errors import ConfigError, ControlError

_log = structlog.get_logger("ambd.control")


@dataclass(slots=True, eq=False)          # eq=False: compared and hashed by identity
class _Client:
    """One connection: its peer credentials, its writer and its subscription's state."""
    peer: dict
    writer: asyncio.StreamWriter
    sub: object = None
    sub_id: object = None
    sub_task: object = None
    sub_thread: object = None
    dropped: int = 0
    events: int = 0
    stalled_since: float | None = None
    closing: bool = False


class ControlServer:
    """Serve the control protocol on a Unix socket, calling ``api`` (a ControlAPI).

    ``start()`` binds (raising :class:`~daemon.errors.ControlError` or ``OSError`` with the reason
    on failure) and returns once the server accepts; ``stop()`` closes every connection, ends
    subscriptions and removes the socket file.  Both are called from the supervisor; neither is
    RT-safe (nor needs to be: this never runs in the hard loop).
    """

    #: how long a refused connection waits for the client's request before it closes (s)
    REFUSE_LINGER_S = 1.0

    def __init__(self, api, path: str, mode: int = 0o660, group: int | str | None = None,
                 max_line: int = 65536, max_clients: int = 64, *, call_timeout: float = 300.0,
                 write_timeout: float = 10.0, stall_timeout: float = 30.0,
                 idle_timeout: float = 3600.0, sub_high_water: int = 256 * 1024,
                 workers: int = 4):
        if not isinstance(path, str) or not path or "\x00" in path:
            raise ConfigError(f"control socket path must be a non-empty path string, got {path!r}")
        path = os.path.abspath(path)
        if len(os.fsencode(path)) > SUN_PATH_MAX:
            raise ConfigError(f"control socket path {path} is {len(os.fsencode(path))} bytes; a "
                              f"Unix socket path must be at most {SUN_PATH_MAX}")
        if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode <= 0o777:
            raise ConfigError(f"control socket mode must be an octal permission like 0o660, got "
                              f"{mode!r}")
        if not mode & stat.S_IWUSR:
            raise ConfigError(f"control socket mode {mode:04o} must let the owner write (0o200)")
        for name, val in (("max_line", max_line), ("max_clients", max_clients),
                          ("workers", workers)):
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise ConfigError(f"control socket {name} must be an integer >= 1, got {val!r}")
        self.api = api
        self.path = path
        self.mode = mode
        self.gid = resolve_group(group)
        self.group_given = group is not None
        self.max_line = max_line
        self.max_clients = max_clients
        self.call_timeout = call_timeout
        self.write_timeout = write_timeout
        self.stall_timeout = stall_timeout
        self.idle_timeout = idle_timeout
        self.sub_high_water = sub_high_water
        self.owner_uid = os.geteuid()
        self._workers = workers
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.AbstractServer | None = None
        self._sock: socket.socket | None = None
        self._ino: tuple[int, int] | None = None
        self._clients: set[_Client] = set()
        self._tasks: set[asyncio.Task] = set()
        self._fast: concurrent.futures.ThreadPoolExecutor | None = None
        self._slow: concurrent.futures.ThreadPoolExecutor | None = None
        self._stopping = threading.Event()
        self.stats = {"connections": 0, "refused": 0, "requests": 0, "errors": 0,
                      "events_sent": 0, "events_dropped": 0, "overlong": 0, "too_many": 0}

    # --- lifecycle -----------------------------------------------------------------------
    def _bind(self) -> socket.socket:
        gid = self.gid if self.group_given else None
        prepare_socket_dir(self.path, self.mode, gid)
        check_socket_path(self.path)
        # bind under a temporary name, set mode and group, then rename into place, so the
        # socket never appears under its name with the umask's permissions
        tmp = os.path.join(os.path.dirname(self.path), f".ctl{os.getpid()}.{threading.get_ident() % 10000}")
        if len(os.fsencode(tmp)) > SUN_PATH_MAX:
            raise ConfigError(f"control socket directory {os.path.dirname(self.path)} is too long "
                              f"for a Unix socket path (at most {SUN_PATH_MAX - 16} bytes)")
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(tmp)
            os.chmod(tmp, self.mode)
            if self.group_given and os.stat(tmp).st_gid != self.gid:
                try:
                    os.chown(tmp, -1, self.gid)
                except PermissionError as exc:
                    raise ControlError(f"cannot give control socket group {self.gid}: "
                                       f"{exc.strerror} (the daemon must be root or a member)") from None
            sock.listen(max(16, self.max_clients))
            os.rename(tmp, self.path)
        except BaseException:
            sock.close()
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        st = os.lstat(self.path)
        self._ino = (st.st_dev, st.st_ino)
        sock.setblocking(False)
        return sock

    def start(self) -> None:
        """Bind the socket and start serving in a background thread (not RT-safe)."""
        if self._thread is not None:
            raise ControlError("control server already started")
        self._stopping.clear()
        self._sock = self._bind()
        self._fast = concurrent.futures.ThreadPoolExecutor(self._workers, "ambd-ctl-query")
        self._slow = concurrent.futures.ThreadPoolExecutor(self._workers, "ambd-ctl-change")
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, args=(ready, failure),
                                        name="ambd-control", daemon=True)
        self._thread.start()
        ready.wait(10.0)
        if failure:
            self._thread.join(1.0)
            self._thread = None
            self._cleanup_file()
            raise failure[0]
        _log.info("control socket listening", path=self.path, mode=f"{self.mode:04o}",
                  gid=self.gid)

    def _run(self, ready: threading.Event, failure: list) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(
                asyncio.start_unix_server(self._handle, sock=self._sock, limit=self.max_line + 2))
        except BaseException as exc:  # pragma: no cover - start_unix_server on a bound socket
            failure.append(exc)
            ready.set()
            loop.close()
            return
        ready.set()
        try:
            loop.run_forever()
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()

    def stop(self, timeout: float = 5.0) -> None:
        """Close every connection, end subscriptions, remove the socket file (not RT-safe)."""
        self._stopping.set()
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            fut = asyncio.run_coroutine_threadsafe(self._shutdown(), loop)
            try:
                fut.result(timeout)
            except (concurrent.futures.TimeoutError, RuntimeError):
                pass
            loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout)
        for pool in (self._fast, self._slow):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        self._cleanup_file()
        self._thread = None
        self._loop = None

    def _cleanup_file(self) -> None:
        try:
            st = os.lstat(self.path)
            if self._ino == (st.st_dev, st.st_ino):
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    async def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
        for client in list(self._clients):
            self._close_client(client)
        tasks = [t for t in self._tasks if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=2.0)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    # --- per connection --------------------------------------------------------------------
    def _close_client(self, client: _Client) -> None:
        if client.closing:
            return
        client.closing = True
        self._end_subscription(client)
        try:
            client.writer.close()
        except Exception:  # pragma: no cover - transport already gone
            pass

    def _end_subscription(self, client: _Client) -> None:
        sub, client.sub = client.sub, None
        if client.sub_task is not None:
            client.sub_task.cancel()
            client.sub_task = None
        if sub is not None:
            try:
                sub.close()
            except Exception as exc:
                _log.warning("subscription close failed", error=str(exc))

    def _write(self, client: _Client, obj: dict) -> None:
        if client.closing or client.writer.is_closing():
            return
        try:
            client.writer.write(encode(obj))
        except Exception as exc:
            _log.warning("control reply could not be encoded", error=f"{type(exc).__name__}: {exc}")
            client.writer.write(encode(error_reply(obj.get("id"), "internal error: the reply "
                                                   "could not be encoded as JSON")))

    async def _reply(self, client: _Client, obj: dict) -> bool:
        """Write one reply and wait until the client takes it; False (and closed) if it will not."""
        self._write(client, obj)
        try:
            await asyncio.wait_for(client.writer.drain(), self.write_timeout)
        except (asyncio.TimeoutError, ConnectionError, OSError):
            self._close_client(client)
            return False
        return not client.closing

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        client = None
        try:
            sock = writer.get_extra_info("socket")
            try:
                peer = peer_credentials(sock)
            except OSError as exc:
                writer.close()
                _log.warning("control peer credentials unavailable", error=str(exc))
                return
            client = _Client(peer, writer)
            self.stats["connections"] += 1
            reason = authorize(peer, owner_uid=self.owner_uid, group_gid=self.gid, mode=self.mode,
                               groups=peer_groups(peer["pid"]) if peer["uid"] != 0 else None)
            if reason is not None:
                self.stats["refused"] += 1
                _log.warning("control connection refused", **peer)
                await self._refuse(client, reader, "permission denied: " + reason)
                return
            if len(self._clients) >= self.max_clients:
                self.stats["too_many"] += 1
                await self._refuse(client, reader, f"too many clients ({self.max_clients} "
                                                   "connected); try again later")
                return
            self._clients.add(client)
            await self._serve(client, reader)
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # never let one connection take the server down
            _log.error("control connection failed", error=f"{type(exc).__name__}: {exc}")
        finally:
            if client is not None:
                self._clients.discard(client)
                self._close_client(client)
            self._tasks.discard(task)

    async def _refuse(self, client: _Client, reader: asyncio.StreamReader, message: str) -> None:
        """Tell a refused client why, then close -- after its first request has arrived (or
        ``REFUSE_LINGER_S``): closed at once, a client whose request was still on its way got
        EPIPE on its send (or its reply discarded by the reset), never the reason."""
        self._write(client, error_reply(None, message))
        try:
            await asyncio.wait_for(client.writer.drain(), self.REFUSE_LINGER_S)
            client.writer.write_eof()
            await asyncio.wait_for(reader.readline(), self.REFUSE_LINGER_S)
        except Exception:
            pass
        client.writer.close()

    async def _serve(self, client: _Client, reader: asyncio.StreamReader) -> None:
        buf = bytearray()
        while not client.closing:
            try:
                chunk = await asyncio.wait_for(reader.read(65536), self.idle_timeout)
            except asyncio.TimeoutError:
                if client.sub is not None:       # a subscriber need not send anything
                    continue
                await self._reply(client, error_reply(None, f"idle for {self.idle_timeout:g} s; "
                                                             "closing"))
                return
            except (ConnectionError, OSError):
                return
            if not chunk:                        # client went (or half-closed its side):
                if buf.strip() and len(buf) <= self.max_line:
                    await self._request(client, bytes(buf))   # answer a last unterminated line
                return
            buf += chunk
            while True:
                nl = buf.find(b"\n")
                if nl < 0:
                    break
                line = bytes(buf[:nl])
                del buf[: nl + 1]
                if len(line) > self.max_line:
                    await self._overlong(client)
                    return
                if not line.strip():
                    continue
                if not await self._request(client, line):
                    return
            if len(buf) > self.max_line:
                await self._overlong(client)
                return

    async def _overlong(self, client: _Client) -> None:
        self.stats["overlong"] += 1
        await self._reply(client, error_reply(None, f"request line longer than {self.max_line} "
                                                    "bytes; closing the connection"))
        self._close_client(client)

    async def _request(self, client: _Client, line: bytes) -> bool:
        self.stats["requests"] += 1
        try:
            req = parse_request(line)
        except RequestError as exc:
            self.stats["errors"] += 1
            return await self._reply(client, error_reply(exc.id, exc.message))
        if req.cmd == "subscribe":
            return await self._subscribe(client, req)
        if req.cmd == "unsubscribe":
            if client.sub is None:
                return await self._reply(client, error_reply(req.id, "not subscribed"))
            info = {"unsubscribed": client.sub_id, "events": client.events,
                    "dropped": client.dropped}
            self._end_subscription(client)
            return await self._reply(client, ok_reply(req.id, info))
        reply = await self._call(req, client.peer)
        if not reply["ok"]:
            self.stats["errors"] += 1
        return await self._reply(client, reply)

    def _invoke(self, req: Request, peer: dict):
        a, api = req.args, self.api
        cmd = req.cmd
        if cmd == "status":
            return api.status()
        if cmd == "get":
            return api.get(a["key"], a["axis"])
        if cmd == "set":
            return api.set(a["key"], a["value"], a["axes"], peer)
        if cmd == "enable":
            return api.enable(a["axes"], peer)
        if cmd == "disable":
            return api.disable(a["axes"], peer)
        if cmd == "reset":
            return api.reset(a["axes"], peer)
        if cmd == "identify":
            return api.identify(peer)
        if cmd == "record":
            return api.record(a["action"], a["path"], a["seconds"], peer, mkdir=a["mkdir"],
                              overwrite=a["overwrite"])
        if cmd == "version":
            result = api.version()
            if isinstance(result, dict):
                result = {**result, "protocol": PROTOCOL_VERSION}
            return result
        raise ControlError(f"command {cmd} has no handler")  # pragma: no cover

    async def _call(self, req: Request, peer: dict) -> dict:
        quick = req.cmd in ("status", "get", "version") or (
            req.cmd == "record" and req.args["action"] == "status")
        pool = self._fast if quick else self._slow
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(pool, self._invoke, req, dict(peer))
        try:
            result = await asyncio.wait_for(fut, self.call_timeout)
        except ControlError as exc:
            return error_reply(req.id, str(exc) or f"{req.cmd} refused")
        except asyncio.TimeoutError:
            return error_reply(req.id, f"{req.cmd}: the daemon did not answer within "
                                       f"{self.call_timeout:g} s")
        except (RuntimeError, concurrent.futures.CancelledError) as exc:
            if self._stopping.is_set():
                return error_reply(req.id, f"{req.cmd}: the daemon is shutting down")
            _log.error("control command failed", cmd=req.cmd, error=f"{type(exc).__name__}: {exc}")
            return error_reply(req.id, f"{req.cmd}: internal error: {type(exc).__name__}: {exc}")
        except Exception as exc:
            _log.error("control command failed", cmd=req.cmd, error=f"{type(exc).__name__}: {exc}")
            return error_reply(req.id, f"{req.cmd}: internal error: {type(exc).__name__}: {exc}")
        return ok_reply(req.id, result)

    # --- subscriptions ---------------------------------------------------------------------
    async def _subscribe(self, client: _Client, req: Request) -> bool:
        if client.sub is not None:
            return await self._reply(client, error_reply(
                req.id, f"already subscribed on this connection (id {shorten(client.sub_id)}); "
                        "send unsubscribe first or open another connection"))
        loop = asyncio.get_running_loop()
        rate = req.args["rate_hz"]
        try:
            sub = await asyncio.wait_for(
                loop.run_in_executor(self._fast, self.api.subscribe, rate), self.call_timeout)
        except ControlError as exc:
            return await self._reply(client, error_reply(req.id, str(exc) or "subscribe refused"))
        except Exception as exc:
            _log.error("control subscribe failed", error=f"{type(exc).__name__}: {exc}")
            return await self._reply(client, error_reply(
                req.id, f"subscribe: internal error: {type(exc).__name__}: {exc}"))
        client.sub, client.sub_id = sub, req.id
        client.dropped = client.events = 0
        client.stalled_since = None
        granted = getattr(sub, "rate_hz", rate)          # the daemon may cap the rate
        if isinstance(granted, bool) or not isinstance(granted, (int, float)):
            granted = rate
        ok = await self._reply(client, ok_reply(req.id, {"subscribed": True,
                                                          "rate_hz": float(granted)}))
        if not ok:
            return False
        client.sub_task = asyncio.ensure_future(self._pump(client, sub, req.id))
        return True

    async def _pump(self, client: _Client, sub, sub_id) -> None:
        """Move messages from the subscription (a blocking ``get``) to the client, dropping and
        counting them while the client does not keep up; close it after ``stall_timeout``."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue()
        stop = threading.Event()

        def pull() -> None:     # in its own thread: sub.get blocks
            while not stop.is_set() and not self._stopping.is_set():
                try:
                    msg = sub.get(0.2)
                except Exception as exc:   # the subscription ended (daemon stopping, ...)
                    loop.call_soon_threadsafe(queue.put_nowait, ("end", str(exc)))
                    return
                if msg is None:
                    continue
                batch = [msg]
                while len(batch) < 512:
                    try:
                        more = sub.get(0)
                    except Exception:
                        break
                    if more is None:
                        break
                    batch.append(more)
                try:
                    loop.call_soon_threadsafe(queue.put_nowait, ("data", batch))
                except RuntimeError:        # loop closed
                    return

        thread = threading.Thread(target=pull, name="ambd-ctl-sub", daemon=True)
        thread.start()
        transport = client.writer.transport
        try:
            while not client.closing and client.sub is sub:
                kind, payload = await queue.get()
                if kind == "end":
                    self._write(client, {"id": sub_id, "event": "end",
                                         "reason": payload or "subscription ended",
                                         "dropped": client.dropped})
                    break
                for msg in payload:
                    if transport.get_write_buffer_size() > self.sub_high_water:
                        client.dropped += 1
                        self.stats["events_dropped"] += 1
                        now = time.monotonic()
                        if client.stalled_since is None:
                            client.stalled_since = now
                        elif now - client.stalled_since > self.stall_timeout:
                            _log.warning("control subscriber stalled; closing", **client.peer,
                                         dropped=client.dropped)
                            self._close_client(client)
                            return
                        continue
                    client.stalled_since = None
                    client.events += 1
                    self.stats["events_sent"] += 1
                    self._write(client, {"id": sub_id, "event": "telemetry",
                                         "dropped": client.dropped, "data": msg})
        except asyncio.CancelledError:
            pass
        finally:
            stop.set()
            if client.sub is sub:
                client.sub_task = None          # do not cancel ourselves
                self._end_subscription(client)
