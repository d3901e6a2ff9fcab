"""Who may use an affviz server, and the one place that reaches into viser's internals to enforce it.

The rules (README, "Security"):

- **Origin and Host.** A browser sends ``Origin`` with every websocket handshake. It must be the page's own origin:
  the same host (``localhost``, ``127.0.0.1`` and ``[::1]`` count as one) and port as the ``Host`` header the
  request was sent to. A page of any other site or port — even another server on this machine — is refused before
  the websocket opens, so it never receives a frame. While the server is bound to a loopback address the ``Host``
  header must name loopback too, so a DNS-rebinding site (``evil.example`` resolving to 127.0.0.1) is refused.
  A request without ``Origin`` comes from a program, not from a page; it is let through on the token rule alone.
- **Token.** Bound to anything but loopback (``--host 0.0.0.0``), every request — the page and the websocket — needs
  the server's secret token (``secrets.token_urlsafe``, printed in the URL at start, or ``--token`` /
  ``$AFFVIZ_TOKEN``), given as ``?token=...``, as ``Authorization: token ...``, or as the cookie the page gets once
  it was opened with the token. Compared in constant time. On loopback a token is needed only if one was set.
- **Uploads.** An upload larger than the limit is dropped as soon as the browser announces it (or as soon as its
  parts pass the limit), so it never accumulates in memory.
- **Who is connected.** :func:`peer_of` gives the address a tab connected from, so edits can be recorded as typed
  by that connection (the Author field alone can be anything).
- **The page's address.** viser 1.1's page opens its websocket at the bare path (its client drops the query), so the
  server cannot read ``?sample=...`` at connect. Each tab's page therefore reports its own address once, with a GET
  of :data:`PAGE_REPORT_PATH` carrying a per-tab secret (:meth:`AccessGuard.wrap` answers it, after the same
  Origin / Host / token checks as every request): a foreign page cannot guess the secret.

viser 1.1 serves its page and websocket with ``websockets.asyncio.server.serve(..., process_request=...)`` from
inside ``viser.infra.WebsockServer`` and offers no hook for it. :func:`start_guarded` therefore replaces
``websockets.asyncio.server.serve`` *only while* ``viser.ViserServer`` starts (under a lock, restored at once),
chaining :class:`AccessGuard` in front of viser's own ``process_request``; if viser no longer calls ``serve`` that
way the server is stopped and an error raised (fail closed), and ``tests/test_security.py`` checks every viser
internal used here.
"""
from __future__ import annotations

import hmac
import http
import ipaddress
import os
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qs, urlsplit

__all__ = ["AccessGuard", "TOKEN_ENV", "is_loopback", "make_token", "peer_of", "start_guarded", "limit_uploads"]

TOKEN_ENV = "AFFVIZ_TOKEN"
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
DEFAULT_PORTS = {"http": 80, "ws": 80, "https": 443, "wss": 443}
PAGE_REPORT_PATH = "/affviz/page"   # ?tab=<per-tab secret>&q=<the page's location.search>


def is_loopback(host: str) -> bool:
    """True for a loopback host name or address (``localhost``, ``127.0.0.1``, ``127.x.y.z``, ``::1``)."""
    h = (host or "").strip().strip("[]").lower()
    if h in LOOPBACK_NAMES or h.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def make_token() -> str:
    return secrets.token_urlsafe(32)


def _split_hostport(value: str, default_port: int | None) -> tuple[str, int | None] | None:
    """'host:port' / '[v6]:port' / 'host' -> (host lower-cased without brackets, port); None when malformed."""
    value = value.strip()
    if not value:
        return None
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        host, rest = value[1:end], value[end + 1:]
        if rest and not rest.startswith(":"):
            return None
        port_s = rest[1:] if rest else ""
    elif value.count(":") == 1:
        host, _, port_s = value.partition(":")
    elif ":" in value:  # a bare IPv6 address
        host, port_s = value, ""
    else:
        host, port_s = value, ""
    if port_s:
        if not port_s.isdigit():
            return None
        return host.lower(), int(port_s)
    return host.lower(), default_port


def _one(headers, name: str) -> str | None:
    """The header's single value (None when absent); ValueError when it is given more than once."""
    get_all = getattr(headers, "get_all", None)
    values = get_all(name) if get_all is not None else [v for v in [headers.get(name)] if v is not None]
    if len(values) > 1:
        raise ValueError(f"more than one {name} header")
    return values[0] if values else None


def _same_host(a: str, b: str) -> bool:
    return a == b or (is_loopback(a) and is_loopback(b))


@dataclass
class Verdict:
    ok: bool
    why: str = ""
    set_cookie: bool = False   # the request carried a good ?token=: give the page the cookie


class AccessGuard:
    """Decides every HTTP request and websocket handshake of one server (see the module's docstring).

    ``host``: the address the server is bound to; ``token``: the secret, or None for none (allowed only when
    ``host`` is loopback).
    """

    def __init__(self, host: str, token: str | None):
        self.loopback = is_loopback(host)
        if token is not None and not token:
            raise ValueError("the token must not be empty")
        if token is None and not self.loopback:
            raise ValueError("a server bound beyond loopback needs a token")
        self.token = token
        self._token_bytes = token.encode() if token else b""
        # on_page_report(tab secret, the page's query string): called on viser's event loop (keep it short).
        self.on_page_report: Callable[[str, str], None] | None = None

    # --- the rules ---------------------------------------------------------------------------------------------
    def cookie_name(self, port: int) -> str:
        return f"affviz-token-{port}"

    def _token_ok(self, candidate: str | None) -> bool:
        if not candidate:
            return False
        return hmac.compare_digest(candidate.encode("utf-8", "surrogateescape"), self._token_bytes)

    def decide(self, *, path: str, headers, port: int) -> Verdict:
        """``headers``: websockets' Headers (or a mapping with case-insensitive ``get``); ``port``: the local port.
        A header that should appear once but appears more often refuses the request."""
        try:
            return self._decide(path, {k: _one(headers, k) for k in ("Host", "Origin", "Authorization", "Cookie")},
                                port)
        except ValueError as exc:
            return Verdict(False, str(exc))

    def _decide(self, path: str, headers: dict, port: int) -> Verdict:
        host_header = headers.get("Host")
        host = _split_hostport(host_header, None) if host_header else None
        if host_header and host is None:
            return Verdict(False, "malformed Host header")
        if self.loopback and host is not None and not is_loopback(host[0]):
            # DNS rebinding: a site whose name resolves to 127.0.0.1 reaches a loopback server with its own name.
            return Verdict(False, f"this server answers only to localhost, not to {host_header!r}")
        origin = headers.get("Origin")
        if origin is not None:
            if host is None:
                return Verdict(False, "a browser request without a Host header")
            parts = urlsplit(origin.strip())
            if parts.scheme not in ("http", "https") or not parts.hostname:
                return Verdict(False, f"requests from origin {origin!r} are refused")
            try:
                o_port = parts.port or DEFAULT_PORTS[parts.scheme]
            except ValueError:
                return Verdict(False, f"requests from origin {origin!r} are refused")
            h_name, h_port = host
            h_port = h_port or DEFAULT_PORTS[parts.scheme]
            if not (_same_host(parts.hostname.lower(), h_name) and o_port == h_port):
                return Verdict(False, f"requests from origin {origin!r} are refused: only pages of this server "
                                      "may use it")
        if self.token is None:
            return Verdict(True)
        query = parse_qs(urlsplit(path).query)
        given = query.get("token", [None])[-1]
        if self._token_ok(given):
            return Verdict(True, set_cookie=True)
        auth = headers.get("Authorization") or ""
        scheme, _, value = auth.partition(" ")
        if scheme.lower() in ("token", "bearer") and self._token_ok(value.strip()):
            return Verdict(True)
        try:
            jar = SimpleCookie(headers.get("Cookie") or "")
        except CookieError:
            jar = SimpleCookie()
        morsel = jar.get(self.cookie_name(port))
        if morsel is not None and self._token_ok(morsel.value):
            return Verdict(True)
        return Verdict(False, "this affviz server needs its access token: open the address `affviz serve` printed "
                              "(it ends in ?token=...)" if given is None else "wrong access token")

    # --- websockets' process_request ---------------------------------------------------------------------------
    def wrap(self, inner: Callable | None) -> Callable:
        """A ``process_request`` that applies the rules, then hands allowed requests to ``inner`` (viser's)."""
        guard = self

        def process_request(connection, request):
            try:
                port = int(connection.local_address[1])
            except Exception:  # noqa: BLE001 — no socket: refuse rather than guess
                return connection.respond(http.HTTPStatus.FORBIDDEN, "affviz: refused\n")
            try:
                verdict = guard.decide(path=request.path, headers=request.headers, port=port)
            except Exception:  # noqa: BLE001 — fail closed
                verdict = Verdict(False, "refused")
            if not verdict.ok:
                return connection.respond(http.HTTPStatus.FORBIDDEN, f"affviz: {verdict.why}\n")
            if urlsplit(request.path).path == PAGE_REPORT_PATH:
                guard._page_report(request.path)
                return connection.respond(http.HTTPStatus.NO_CONTENT, "")
            response = inner(connection, request) if inner is not None else None
            if response is not None and verdict.set_cookie and guard.token and response.status_code == 200:
                response.headers["Set-Cookie"] = (f"{guard.cookie_name(port)}={guard.token}; Path=/; HttpOnly; "
                                                  "SameSite=Strict")
            return response

        return process_request

    def _page_report(self, path: str) -> None:
        if self.on_page_report is None:
            return
        try:
            query = parse_qs(urlsplit(path).query, keep_blank_values=True, max_num_fields=4)
            self.on_page_report(query.get("tab", [""])[-1], query.get("q", [""])[-1])
        except Exception:  # noqa: BLE001 — a malformed report is dropped; the page stays as it is
            pass


# --- viser ---------------------------------------------------------------------------------------------------------
_START_LOCK = threading.Lock()


def start_guarded(guard: AccessGuard, **viser_kwargs):
    """``viser.ViserServer(**viser_kwargs)`` with ``guard`` deciding every request before viser sees it.

    Raises RuntimeError (after stopping the server) when viser did not start its server through the hook — a viser
    release that serves differently must not run unguarded.
    """
    import viser
    import websockets.asyncio.server as ws_server

    installed: list[bool] = []
    with _START_LOCK:
        original = ws_server.serve

        def serve(handler, *args, process_request=None, **kwargs):
            # Only viser's own server (its handler is a closure in WebsockServer._background_worker) is guarded.
            if "WebsockServer" in getattr(handler, "__qualname__", ""):
                process_request = guard.wrap(process_request)
                installed.append(True)
            return original(handler, *args, process_request=process_request, **kwargs)

        # websockets types ``serve`` as a class; it is swapped for this function only while viser starts.
        ws_server.serve = serve  # type: ignore[assignment]
        try:
            server = viser.ViserServer(**viser_kwargs)
        finally:
            ws_server.serve = original
    if not installed:
        server.stop()
        raise RuntimeError(f"affviz could not install its access check in viser {viser.__version__} (it no longer "
                           "starts its server with websockets.asyncio.server.serve): refusing to serve unguarded")
    return server


def peer_of(server, client_id: int) -> str:
    """The address the tab ``client_id`` connected from (``"127.0.0.1"``), or ``"unknown address"``."""
    try:
        connection = server._websock_server._live_connections[client_id]  # viser internal (tested)
        return str(connection.remote_address[0])
    except Exception:  # noqa: BLE001
        return "unknown address"


def limit_uploads(client, max_bytes: int, on_refused: Callable[[str, int], None]) -> None:
    """Drop any upload of this tab larger than ``max_bytes`` as soon as that is known: its announced size, or the
    bytes received so far. ``on_refused(file name, bytes)`` is called once per dropped upload (on viser's event
    loop thread: keep it short).

    viser buffers every part of an upload until the last arrives and only then calls ``on_upload``; this hooks its
    per-tab upload table (``GuiApi._current_file_upload_states``, checked by the tests) right after viser's own
    handlers, so the bytes of a refused upload are released at once and later parts are ignored.
    """
    from viser import _messages

    gui = client.gui
    connection = client._websock_connection   # viser internal (tested)
    states = gui._current_file_upload_states  # viser internal (tested)

    def finish_on_client(uuid: str, transfer: str, total: int) -> None:
        # Tell the page the transfer is over, so its progress message does not wait forever.
        connection.queue_message(_messages.FileTransferPartAck(source_component_uuid=uuid, transfer_uuid=transfer,
                                                               transferred_bytes=total, total_bytes=total))

    def on_start(_client_id, message) -> None:
        if message.size_bytes > max_bytes:
            states.pop(message.transfer_uuid, None)
            finish_on_client(message.source_component_uuid, message.transfer_uuid, message.size_bytes)
            on_refused(message.filename, int(message.size_bytes))

    def on_part(_client_id, message) -> None:
        state = states.get(message.transfer_uuid)
        if state is not None and state["transferred_bytes"] > min(max_bytes, state["total_bytes"]):
            states.pop(message.transfer_uuid, None)
            finish_on_client(message.source_component_uuid, message.transfer_uuid, state["total_bytes"])
            on_refused(state["filename"], int(state["transferred_bytes"]))

    connection.register_handler(_messages.FileTransferStartUpload, on_start)
    connection.register_handler(_messages.FileTransferPart, on_part)


def token_from_env() -> str | None:
    return os.environ.get(TOKEN_ENV) or None
