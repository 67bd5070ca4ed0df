"""The live view's web server: one page, its WebSocket, on a thread of its own.

An aiohttp application on its own asyncio loop in a daemon thread, in the server's
own process for a run (:mod:`cartpole.hil.live.serve`, fed through a
:class:`PipeFeed`), in ``cartpole view``'s process for a log. It serves
``/?token=TOKEN`` (the page), ``/static/...`` (its script, style and the vendored
uPlot) and ``/ws?token=TOKEN`` (rows and events out, DISARM and tunes in). It
reads the loop's decimated rows from its pipe every :data:`PUMP_S` and keeps the
whole run's, so that a page opened late, or after the end, draws the whole run.

Hostile network assumed: it binds loopback unless ``allow_remote``; every request
to the page or the socket needs the run's token (compared with
:func:`hmac.compare_digest`); on loopback the ``Host`` header must name loopback
(a DNS-rebinding page sends its own name) and a browser's ``Origin`` must be the
page's own; sockets, requests in flight, request bodies, socket messages and
commands a second are capped. Every refusal is counted (:meth:`LiveServer.counts`)
and changes nothing. Nothing here can hold up the loop: it runs in another process,
and the loop's ends of the two pipes between them never wait.
"""
from __future__ import annotations

import asyncio
import hmac
import json
import math
import os
import secrets
import threading
import time
from importlib import resources

from cartpole.errors import InvalidValueError
from cartpole.hil.live.feed import FEED_FIELDS, Disarm, Tune, command_line

__all__ = ["LiveServer", "PipeFeed", "MAX_CLIENTS", "MAX_INFLIGHT", "MAX_MESSAGE", "MAX_COMMANDS_S",
           "PUMP_S", "LOOPBACK_HOSTS"]

MAX_CLIENTS = 16              # open sockets (a page each: ten tabs fit)
MAX_INFLIGHT = 32             # HTTP requests being handled at once
MAX_MESSAGE = 1024            # bytes of a socket message or request body
MAX_COMMANDS_S = 10           # commands a second from one socket
PUMP_S = 0.02                 # how often the loop's rows are taken (50 Hz)
SEND_ROWS = 5000              # rows in one message at most (a page catching up)
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
PAGE_FILES = {"live.js": "text/javascript", "live.css": "text/css",
              "uPlot.iife.min.js": "text/javascript", "uPlot.min.css": "text/css"}
HEADERS = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer",
           "X-Content-Type-Options": "nosniff", "X-Frame-Options": "DENY",
           "Content-Security-Policy": "default-src 'self'; connect-src 'self'; "
                                      "frame-ancestors 'none'"}


class PipeFeed:
    """The server's ends of a :class:`~cartpole.hil.live.feed.LiveFeed`'s pipes.

    :meth:`poll` returns the messages the loop wrote since the last call (``{"r": row}``,
    ``{"e": event}``, ``{"end": ...}``, ``{"counts": true}``, ``{"close": true}``), or None
    once the loop's process closed its end; :meth:`send` queues a command, False when the
    pipe is full (the loop takes one a period)."""

    def __init__(self, rows_fd: int, commands_fd: int):
        self.rows_fd, self.commands_fd = rows_fd, commands_fd
        os.set_blocking(rows_fd, False)
        os.set_blocking(commands_fd, False)
        self._buffer = b""

    def poll(self) -> list | None:
        chunks = []
        while True:
            try:
                chunk = os.read(self.rows_fd, 1 << 16)
            except BlockingIOError:
                break
            if not chunk:
                if not chunks:
                    return None
                break
            chunks.append(chunk)
        self._buffer += b"".join(chunks)
        *lines, self._buffer = self._buffer.split(b"\n")
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
        return out

    def send(self, cmd) -> bool:
        try:
            os.write(self.commands_fd, command_line(cmd))
            return True
        except (BlockingIOError, OSError):
            return False


def _page(name: str) -> bytes:
    return resources.files("cartpole.hil.live").joinpath("page", name).read_bytes()


class LiveServer:
    """Serve the live view of a run (``feed``) or of a finished run's log (``history``).

    Parameters
    ----------
    info : dict
        What the page shows beside the traces: ``title``, ``rate``, ``bounds``
        (``x`` [m], ``theta_deg``, ``u`` [N]), ``tunable`` (name: value, min, max, unit).
    feed : PipeFeed, optional
        The running loop's (None: a finished run, ``history`` and ``end`` given).
    history : list of tuple, optional
        Rows of :data:`~cartpole.hil.live.feed.FEED_FIELDS` already known.
    end : dict, optional
        The run's end (``stop_reason``, ``tunes``...): the page freezes on the whole run.
    port : int
        0: any free one (the URL says which).
    allow_remote : bool
        Bind every interface (the page warns); else loopback only.

    Attributes
    ----------
    token : str
        The run's secret, in the URL.
    """

    def __init__(self, info: dict, feed=None, history=None, end=None, port: int = 0,
                 allow_remote: bool = False, on_counts=None):
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise InvalidValueError(f"port={port!r} is not allowed: an integer in [0, 65535] "
                                    "(0: any free port)")
        self.info = {**info, "remote": bool(allow_remote), "fields": FEED_FIELDS}
        self.feed = feed
        self.rows = list(history or [])
        self.events = []
        self.end = end
        self.port = port
        self.allow_remote = bool(allow_remote)
        self.token = secrets.token_urlsafe(18)
        self._counts = {"refused_token": 0, "refused_host": 0, "refused_origin": 0,
                        "refused_over_cap": 0, "refused_oversize": 0,
                        "refused_commands": 0, "commands": 0, "pages": 0, "sockets": 0}
        self._clients = set()
        self._inflight = 0
        self._loop = None
        self._changed = None
        self._ready = threading.Event()
        self._error = None
        self._thread = None
        self._stopping = None
        self._on_counts = on_counts

    # ---- lifecycle (the caller's thread) ------------------------------------------
    @property
    def url(self) -> str:
        host = "127.0.0.1" if not self.allow_remote else "HOST"
        return f"http://{host}:{self.port}/?token={self.token}"

    def start(self) -> str:
        """Bind and serve in a daemon thread; returns the page's URL."""
        self._thread = threading.Thread(target=self._run, name="hil-live", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise InvalidValueError(f"the live view cannot serve on port {self.port}: "
                                    f"{self._error}") from None
        return self.url

    def wait(self) -> None:
        """Until the server stops (a ``close`` from the loop's process, or its end)."""
        if self._thread is not None:
            self._thread.join()

    def finish(self, end: dict) -> None:
        """The run ended: the page shows ``end`` (its stop reason) and the whole run."""
        self.end = end
        self._poke()

    def close(self, linger: float = 0.5) -> None:
        """Stop serving (after ``linger`` s for the last rows and the end to reach the pages)."""
        if self._loop is None or self._thread is None:
            return
        time.sleep(max(0.0, linger))
        try:
            self._loop.call_soon_threadsafe(self._stopping.set)
        except RuntimeError:             # its loop is closed already
            pass
        self._thread.join(10)

    def counts(self) -> dict:
        """Requests served and refused, commands taken: the summary's ``live.requests``."""
        return dict(self._counts)

    def _poke(self) -> None:
        loop = self._loop
        if loop is not None:
            try:
                loop.call_soon_threadsafe(self._notify)
            except RuntimeError:
                pass

    # ---- the server's thread -----------------------------------------------------
    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._serve())
        except Exception as exc:         # bind failures are reported by start()
            self._error = exc
            self._ready.set()
        finally:
            loop.close()

    async def _serve(self) -> None:
        from aiohttp import web

        self._changed = asyncio.Event()
        self._stopping = asyncio.Event()
        app = web.Application(client_max_size=MAX_MESSAGE,
                              middlewares=[self._guard_middleware()])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._socket)
        app.router.add_get("/static/{name}", self._static)
        runner = web.AppRunner(app, access_log=None, handle_signals=False,
                               shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, "0.0.0.0" if self.allow_remote else "127.0.0.1",
                           self.port, backlog=16)
        await site.start()
        self.port = site._server.sockets[0].getsockname()[1]
        self._ready.set()
        pump = asyncio.ensure_future(self._pump())
        await self._stopping.wait()
        pump.cancel()
        for ws in list(self._clients):
            await ws.close()
        await runner.cleanup()

    async def _pump(self) -> None:
        """Take the loop's rows and events every PUMP_S; wake the sockets."""
        feed = self.feed
        while feed is not None:
            messages = feed.poll()
            if messages is None:             # the loop's process is gone
                if self.end is None:
                    self.end = {"stop_reason": "the run's process ended", "tunes": [],
                                "refused": []}
                self._notify()
                await asyncio.sleep(1.0)
                self._stopping.set()
                return
            news = False
            for m in messages:
                if "r" in m:
                    self.rows.append(m["r"])
                    news = True
                elif "e" in m:
                    self._event(m["e"])
                    news = True
                elif "end" in m:
                    self.end = m["end"]
                    news = True
                elif "counts" in m and self._on_counts is not None:
                    self._on_counts(self.counts())
                elif "close" in m:
                    self._stopping.set()
            if news:
                self._notify()
            await asyncio.sleep(PUMP_S)

    def _event(self, e: dict) -> None:
        """An event of the loop's: the page's info follows what runs."""
        self.events.append(e)
        if e.get("type") == "gains":
            self.info["tunable"], self.info["title"] = e["tunable"], e["title"]
        elif e.get("type") == "tune" and e.get("ok") and e["name"] in self.info["tunable"]:
            self.info["tunable"][e["name"]] = [e["new"], *self.info["tunable"][e["name"]][1:]]

    def _notify(self) -> None:
        changed = self._changed
        self._changed = asyncio.Event()
        changed.set()

    # ---- the checks ------------------------------------------------------------
    def _host_ok(self, request) -> bool:
        if self.allow_remote:
            return True
        host = request.headers.get("Host", "")
        return host in {f"{h}:{self.port}" for h in LOOPBACK_HOSTS}

    def _origin_ok(self, request) -> bool:
        origin = request.headers.get("Origin")
        return origin is None or origin == f"http://{request.headers.get('Host', '')}"

    def _token_ok(self, request) -> bool:
        given = request.query.get("token", "")
        return hmac.compare_digest(given.encode("utf-8", "replace"), self.token.encode())

    def _guard_middleware(self):
        from aiohttp import web

        @web.middleware
        async def guard(request, handler):
            if self._inflight >= MAX_INFLIGHT:
                self._counts["refused_over_cap"] += 1
                return web.Response(status=503, text="too many requests at once")
            self._inflight += 1
            try:
                if not self._host_ok(request):
                    self._counts["refused_host"] += 1
                    return web.Response(status=421, text="this server answers to loopback "
                                        "names only (127.0.0.1, localhost, [::1])")
                if request.path != "/" and not request.path.startswith("/static/") \
                        and request.path != "/ws":
                    return web.Response(status=404, text="not found", headers=HEADERS)
                if request.path.startswith("/static/"):
                    return await handler(request)
                if not self._token_ok(request):
                    self._counts["refused_token"] += 1
                    return web.Response(status=403, text="this needs the run's token: open "
                                        "the URL cartpole printed", headers=HEADERS)
                if not self._origin_ok(request):
                    self._counts["refused_origin"] += 1
                    return web.Response(status=403, text="cross-origin requests are refused",
                                        headers=HEADERS)
                if request.content_length and request.content_length > MAX_MESSAGE:
                    self._counts["refused_oversize"] += 1
                    return web.Response(status=413, text="too large")
                return await handler(request)
            finally:
                self._inflight -= 1
        return guard

    # ---- the handlers ----------------------------------------------------------
    async def _index(self, request):
        from aiohttp import web

        self._counts["pages"] += 1
        return web.Response(body=_page("index.html"), content_type="text/html",
                            headers=HEADERS)

    async def _static(self, request):
        from aiohttp import web

        name = request.match_info["name"]
        if name not in PAGE_FILES:                  # a fixed list: no path is ever joined
            return web.Response(status=404, text="not found", headers=HEADERS)
        return web.Response(body=_page(name), content_type=PAGE_FILES[name], headers=HEADERS)

    async def _socket(self, request):
        from aiohttp import WSMsgType, web

        if len(self._clients) >= MAX_CLIENTS:
            self._counts["refused_over_cap"] += 1
            return web.Response(status=503, text=f"at most {MAX_CLIENTS} pages at once")
        ws = web.WebSocketResponse(max_msg_size=MAX_MESSAGE, heartbeat=10.0)
        await ws.prepare(request)
        self._clients.add(ws)
        self._counts["sockets"] += 1
        client = f"{request.remote}"
        sender = asyncio.ensure_future(self._send(ws))
        window = []                          # when this socket's last commands came [s]
        try:
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    if msg.type == WSMsgType.ERROR:
                        self._counts["refused_oversize"] += 1
                    break
                now = time.monotonic()
                window = [w for w in window if now - w < 1.0]
                if len(window) >= MAX_COMMANDS_S:
                    self._counts["refused_commands"] += 1
                    continue
                window.append(now)
                reply = self._command(msg.data, client)
                if reply is not None:
                    await ws.send_str(json.dumps(reply))
        finally:
            sender.cancel()
            self._clients.discard(ws)
        return ws

    def _command(self, text: str, client: str) -> dict | None:
        """One command from a page: queued for the loop, or why not (sent back)."""
        try:
            cmd = json.loads(text)
        except ValueError:
            cmd = None
        kind = cmd.get("type") if isinstance(cmd, dict) else None
        if self.feed is None or self.end is not None:
            self._counts["refused_commands"] += 1
            return {"type": "refused", "message": "the run has ended: nothing to command"}
        now = time.perf_counter()
        if kind == "disarm":
            queued = self.feed.send(Disarm(now, client))
        elif kind == "tune":
            name, value = cmd.get("name"), cmd.get("value")
            if not isinstance(name, str) or len(name) > 64:
                self._counts["refused_commands"] += 1
                return {"type": "refused", "message": "a tune names a gain"}
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                self._counts["refused_commands"] += 1
                return {"type": "refused", "name": name,
                        "message": f"{name}={value!r} is not allowed: it must be a finite number"}
            queued = self.feed.send(Tune(name, float(value), now, client))
        else:
            self._counts["refused_commands"] += 1
            return {"type": "refused", "message": "commands: disarm, tune"}
        if not queued:
            self._counts["refused_commands"] += 1
            return {"type": "refused", "message": "too many commands waiting for the loop"}
        self._counts["commands"] += 1
        return None

    async def _send(self, ws) -> None:
        """This page's rows and events since the last message, whenever there are new ones:
        a slow page gets bigger messages less often, and holds up nothing else."""
        await ws.send_str(json.dumps({"type": "hello", "info": self.info}))
        sent_rows = sent_events = 0
        ended = False
        while not ws.closed:
            changed = self._changed
            rows, events = self.rows, self.events
            while sent_rows < len(rows) or sent_events < len(events):
                chunk = rows[sent_rows:sent_rows + SEND_ROWS]
                news = events[sent_events:]
                sent_rows += len(chunk)
                sent_events += len(news)
                await ws.send_str(json.dumps({"type": "data", "rows": chunk,
                                              "events": news}))
            if self.end is not None and not ended and sent_rows >= len(self.rows):
                ended = True
                await ws.send_str(json.dumps({"type": "end", **self.end}))
            await changed.wait()
