"""The operator view's front door: it listens where the page is served, lets in only requests
that carry the operator token (:mod:`.access`), serves HTTPS when asked, and relays what it lets
in to viser, which listens on a loopback port of its own.

viser's server takes neither a TLS context nor a hook on the request, and its socket carries the
controls (ARM, RESET, …) as much as the pictures; so the check sits here, in front of it. The
relay's own local ports are kept in :attr:`relay_ports`: a click counts only from a socket that
came through here (the operator view checks), so a process on this machine that finds viser's
loopback port still cannot command anything.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import logging
import ssl
from collections.abc import Sequence

from websockets.asyncio.client import ClientConnection, connect
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.http11 import Request, Response
from websockets.typing import Subprotocol

from drivesim.services.viewer.access import AccessGuard
from drivesim.services.viewer.serving import ThreadedServer

log = logging.getLogger("drivesim.viewer.gateway")

MAX_MESSAGE = 50 * 1024 * 1024  # viser's own limit
PASSED_HEADERS = ("Content-Type", "Content-Encoding", "Cache-Control", "Last-Modified", "ETag")


class Gateway(ThreadedServer):
    thread_name = "viewer-gateway"
    what = "the operator view"

    def __init__(
        self, host: str, port: int, upstream_port: int, guard: AccessGuard, tls: ssl.SSLContext | None = None
    ) -> None:
        super().__init__(host, port)
        self.upstream_port = upstream_port
        self.guard = guard
        self._tls = tls
        self.relay_ports: set[int] = set()  # local ports of the relay's sockets to viser
        self.relayed = 0

    async def _serve(self) -> None:
        self._stopped = asyncio.Event()
        async with serve(
            self._relay, self.host, self.requested_port, process_request=self._http, ssl=self._tls,
            compression=None, max_size=MAX_MESSAGE, select_subprotocol=_viser_subprotocol,
        ) as server:  # fmt: skip
            self._server = server
            self.port = int(next(iter(server.sockets)).getsockname()[1])
            self._ready.set()
            await self._stopped.wait()

    # ------------------------------------------------------------ HTTP: the token, then viser's page

    async def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        answer = self.guard.gate(connection, request, control=True)  # the page is the controls
        if answer is not None or request.headers.get("Upgrade", "").lower() == "websocket":
            return answer
        return await asyncio.to_thread(self._fetch, request.path, request.headers.get("Accept-Encoding", ""))

    def _fetch(self, path: str, accept_encoding: str) -> Response:
        conn = http.client.HTTPConnection("127.0.0.1", self.upstream_port, timeout=10.0)
        try:
            conn.request("GET", path, headers={"Accept-Encoding": accept_encoding} if accept_encoding else {})
            got = conn.getresponse()
            body = got.read()
            headers = Headers({k: v for k in PASSED_HEADERS if (v := got.getheader(k)) is not None})
            headers["Content-Length"] = str(len(body))
            return Response(got.status, got.reason, headers, body)
        except OSError as exc:
            body = f"the operator view is not available: {exc}\n".encode()
            return Response(502, "Bad Gateway", Headers({"Content-Length": str(len(body))}), body)
        finally:
            conn.close()

    # ------------------------------------------------------------ the socket: relayed both ways

    async def _relay(self, page: ServerConnection) -> None:
        protocols = [Subprotocol(page.subprotocol)] if page.subprotocol else None
        try:
            async with connect(
                f"ws://127.0.0.1:{self.upstream_port}/", subprotocols=protocols, compression=None,
                max_size=MAX_MESSAGE, open_timeout=10.0,
            ) as viser:  # fmt: skip
                local_port = int(viser.local_address[1])
                self.relay_ports.add(local_port)
                self.relayed += 1
                try:
                    await _both_ways(page, viser)
                finally:
                    self.relay_ports.discard(local_port)
                if viser.close_code not in (None, 1000, 1005, 1006):  # e.g. viser's version check
                    with contextlib.suppress(ConnectionClosed, ValueError):
                        await page.close(viser.close_code, viser.close_reason or "")
        except (OSError, InvalidHandshake, ConnectionClosed, TimeoutError) as exc:
            log.warning("operator view socket from %s not relayed: %s", page.remote_address, exc)


async def _both_ways(page: ServerConnection, viser: ClientConnection) -> None:
    async def pump(src: ServerConnection | ClientConnection, dst: ServerConnection | ClientConnection) -> None:
        with contextlib.suppress(ConnectionClosed):
            async for message in src:
                await dst.send(message)

    tasks = [asyncio.create_task(pump(page, viser)), asyncio.create_task(pump(viser, page))]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def _viser_subprotocol(connection: ServerConnection, offered: Sequence[Subprotocol]) -> Subprotocol | None:
    # viser's page offers its version as a subprotocol; viser itself checks it.
    return next((p for p in offered if p.startswith("viser-v")), None)
