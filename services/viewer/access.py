"""Who may use the viewer's pages: a secret operator token on every control, HTTPS beyond loopback.

- The token is made at each start of the viewer (``secrets.token_urlsafe``) or read from a
  private file (``token_file``). ``drivesim view`` prints the addresses to open with it
  (``http://127.0.0.1:8080/?token=…``); the ``urls`` control operation answers them too (the
  bus is already authenticated), while ``status`` shows them without it.
- A page opened with ``?token=`` is answered with a redirect to the same address without it
  and a cookie holding it (HttpOnly, SameSite=Strict, Secure under HTTPS), so the token leaves
  the address bar and the history, and every later request of the page (its socket included)
  carries it. :func:`check_token` is the one check; :meth:`AccessGuard.gate` applies it to a
  request of a ``websockets`` server.
- A request without the token is refused with 401, one with a wrong token with 403, each with
  a sentence saying what to do, and counted (``auth_refused`` in status). Nothing refused
  reaches the page's server, so nothing refused reaches the bus.
- Every control needs the token, the e-stop too: the operator always has it (it is in the
  address the viewer printed), and an e-stop anyone on the network could latch would stop a
  session at a stranger's whim. The seat's hardwired emergency stop needs nothing.
- Read-only pages (the driver's view) are open on loopback; beyond loopback they need the token
  as well, and the viewer refuses to listen beyond loopback unless it serves HTTPS with the
  rig's ``viewer`` certificate (``drivesim certs``), so the token never crosses the network in
  the clear.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import http
import http.cookies
import logging
import os
import secrets
import ssl
import threading
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from drivesim.common.config import ConfigError
from drivesim.common.security import VIEWER, cert_paths

log = logging.getLogger("drivesim.viewer.access")

TOKEN_PARAM = "token"
MIN_TOKEN_CHARS = 22  # 128 bits of token_urlsafe


def make_token() -> str:
    return secrets.token_urlsafe(32)


def read_token(path: str) -> str:
    """The token in a private file (one line); a file others may read is refused."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        token = p.read_text().strip()
    except OSError as exc:
        raise ConfigError(f"cannot read the token file {path}: {exc.strerror}", "token_file") from None
    if mode & 0o077:
        raise ConfigError(f"{path} may be read by others: chmod 600 it (it holds the operator token)", "token_file")
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise ConfigError(
            f"{path}: the token must be one word of at least {MIN_TOKEN_CHARS} characters "
            '(e.g. python3 -c "import secrets; print(secrets.token_urlsafe(32))")',
            "token_file",
        )
    return token


def server_tls(certs_dir: str) -> ssl.SSLContext:
    """HTTPS with the rig's viewer certificate (``drivesim certs``: serverAuth, names the hosts)."""
    cert, key = cert_paths(certs_dir, VIEWER)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(
            f"cannot load {VIEWER}.pem and {VIEWER}.key from {certs_dir} to serve HTTPS: {exc}; issue them with "
            f"drivesim certs init CA_DIR --identity {VIEWER} --config RIG and copy them there",
            "tls_certs",
        ) from None
    return ctx


@dataclass(frozen=True)
class Verdict:
    status: int  # 200: the right token; 401: none; 403: a wrong one
    from_query: bool = False  # it came in the address (?token=), not in the cookie


def check_token(request: Request, expected: str, cookie: str) -> Verdict:
    """Does ``request`` carry the operator token, in its address or in the cookie ``cookie``?
    Compared in constant time, so the answer's timing tells nothing about the token."""
    query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
    given, from_query = (query.get(TOKEN_PARAM) or [""])[-1], True
    if not given:
        jar = http.cookies.SimpleCookie()
        with contextlib.suppress(http.cookies.CookieError):
            jar.load(request.headers.get("Cookie", ""))
        given, from_query = (jar[cookie].value if cookie in jar else ""), False
    if not given:
        return Verdict(401)
    if not hmac.compare_digest(given.encode(), expected.encode()):
        return Verdict(403)
    return Verdict(200, from_query)


class AccessGuard:
    """The token check of one viewer, shared by its servers (any thread)."""

    def __init__(self, token: str, https: bool, open_reads: bool) -> None:
        self._token = token
        self.https = https
        self.open_reads = open_reads  # read-only pages without the token (on loopback)
        # One cookie per token: two viewers on one host (cookies ignore ports) keep theirs apart.
        self.cookie = "drivesim_" + hashlib.sha256(token.encode()).hexdigest()[:12]
        self._lock = threading.Lock()
        self.refused = 0

    def with_token(self, url: str) -> str:
        return f"{url}{'&' if '?' in url else '?'}{TOKEN_PARAM}={self._token}"

    def gate(self, connection: ServerConnection, request: Request, control: bool) -> Response | None:
        """None to let the request through; else the answer: a refusal, or the redirect that
        moves a token from the address into the cookie."""
        verdict = check_token(request, self._token, self.cookie)
        if verdict.status != 200:
            if not control and self.open_reads:
                return None
            return self._refuse(connection, request, verdict.status)
        is_socket = request.headers.get("Upgrade", "").lower() == "websocket"
        if verdict.from_query and not is_socket:
            return self._store(request)
        return None

    def _refuse(self, connection: ServerConnection, request: Request, status: int) -> Response:
        with self._lock:
            self.refused += 1
            n = self.refused
        if n <= 5 or n % 100 == 0:
            log.warning(
                "refused %s %s from %s: %s operator token (%d refused)", "socket" if "Upgrade" in request.headers
                else "request", urllib.parse.urlsplit(request.path).path, connection.remote_address,
                "no" if status == 401 else "a wrong", n,
            )  # fmt: skip
        if status == http.HTTPStatus.UNAUTHORIZED:
            text = (
                "drivesim viewer: this needs the operator token. Open the address drivesim view printed "
                "(it ends in ?token=...); a new one is made at each start of the viewer.\n"
            )
        else:
            text = (
                "drivesim viewer: wrong operator token (the viewer restarted since?). Open the address "
                "drivesim view printed this time.\n"
            )
        body = text.encode()
        headers = Headers({"Content-Type": "text/plain; charset=utf-8", "Content-Length": str(len(body))})
        headers["Cache-Control"] = "no-store"
        return Response(status, http.HTTPStatus(status).phrase, headers, body)

    def _store(self, request: Request) -> Response:
        parts = urllib.parse.urlsplit(request.path)
        query = [(k, v) for k, v in urllib.parse.parse_qsl(parts.query, keep_blank_values=True) if k != TOKEN_PARAM]
        location = urllib.parse.urlunsplit(("", "", parts.path or "/", urllib.parse.urlencode(query), ""))
        cookie = f"{self.cookie}={self._token}; Path=/; HttpOnly; SameSite=Strict" + ("; Secure" if self.https else "")
        headers = Headers({"Location": location, "Set-Cookie": cookie, "Content-Length": "0"})
        headers["Cache-Control"] = "no-store"
        return Response(http.HTTPStatus.SEE_OTHER, "See Other", headers, b"")


def load_token(token_file: str) -> str:
    """The operator token: from ``token_file``, or a new one for this start."""
    return read_token(os.path.expanduser(token_file)) if token_file else make_token()
