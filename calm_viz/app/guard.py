"""Dashboard security: who may connect, and what a connected client may change.

viser 1.1.1 serves its web client and a websocket on one port with no authentication, no Origin
check and no validation of what a client sends (``GuiUpdateMessage`` may set *any* property of a
handle, to any value). This module closes that, for the servers it is told about (:func:`harden`):

* **Origin and Host.** A websocket handshake must carry an ``Origin`` whose host and port equal the
  request's ``Host`` (the page was served by this dashboard) or an origin given with
  ``--allow-origin``; a missing ``Origin`` (a non-browser client) is accepted. Every request, page
  loads included, must carry a ``Host`` that names this server: ``localhost``, ``127.0.0.1``,
  ``[::1]``, the bind address, and (for a wildcard or non-loopback bind) this machine's name or any
  IP literal. Other requests get HTTP 403. This stops any web page the user visits, and DNS
  rebinding, from driving a dashboard bound to 127.0.0.1. (The policy, and the check of the bind
  address itself, are :mod:`calm_viz.app.hosts`; this module applies them.)
* **Values.** Every ``GuiUpdateMessage`` is checked against its control before viser applies it:
  only ``value`` may be set; a disabled or hidden control takes nothing; a dropdown takes one of its
  options; a checkbox or button a boolean; a slider or number box a finite number (an integer for
  integer controls) within the control's range and :data:`INT_LIMIT`; text at most :data:`TEXT_MAX` characters. A rejected
  value never reaches the handle: the sender's control snaps back and the message is shown.
* **Frames.** An undecodable frame is dropped (the connection stays; after
  :data:`MAX_MALFORMED_PER_CONNECTION` it is closed with 1008) instead of ending the connection with
  a traceback; the message types that would start viser's public share tunnel or a file upload
  (:data:`BLOCKED_MESSAGES`) are dropped. Rejections are counted and the last
  :data:`REJECTION_LOG` kept, each cut to :data:`MESSAGE_CHARS` characters: memory stays bounded
  however much is sent.
* **Fair clients.** One connection delivers at most :data:`MESSAGES_PER_S` messages a second to the
  dashboard (:class:`ClientGate`); beyond that each control's latest value waits its turn and older
  ones are dropped, and more than :data:`FRAMES_PER_S` frames a second are left unread in its socket,
  so a client sending thousands of valid updates a second delays only itself.

What upstream lacks (viser 1.1.1, ``viser/infra/_infra.py``): ``ViserServer`` calls
``websockets.asyncio.server.serve(ws_handler, host, port, process_request=...)`` without
``origins=`` and offers no hook to pass one, or a ``process_request`` of our own; its
``_message_consumer`` lets one undecodable frame end the connection; ``GuiApi._handle_gui_updates``
``setattr``s every property a client names. So :func:`harden` wraps, process-wide but only for the
ports of hardened servers, ``websockets``' ``ServerConnection.handshake`` (adding the check in front
of viser's ``process_request``) and viser's ``_message_consumer``, and replaces the server's
``GuiUpdateMessage`` handler with a validating one that calls viser's own. A server is guarded from
the moment :func:`harden` (or :func:`protect`) returns; :func:`calm_viz.app.server.serve` calls
:func:`protect` right after the server binds.
"""

from __future__ import annotations

import collections
import http
import math
import threading
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from .hosts import OriginPolicy, short

INT_LIMIT = 2 ** 53 - 1
"""Any integer control without a tighter bound: |value| <= 2**53 - 1 (exact in JavaScript and
encodable by msgpack; viser drops every client when it cannot encode a stored value)."""
TEXT_MAX = 1000
"""Longest text a client may put into a text control."""
MAX_MALFORMED_PER_CONNECTION = 10_000
"""Undecodable frames tolerated on one connection before it is closed (code 1008)."""
REJECTION_LOG = 100
"""Rejections kept in :attr:`Guard.rejections` (older ones are only counted)."""
MESSAGE_CHARS = 300
"""A rejection message quotes at most this much of the value."""
MESSAGE_INTERVAL_S = 0.25
"""At most one rejection message per interval is shown in the dashboard (all are counted)."""
MESSAGES_PER_S = 60.0
"""Messages a second one connection may deliver to the dashboard (a browser's slider drag sends
about as many); beyond it they are coalesced per control (:class:`ClientGate`)."""
MESSAGE_BURST = 20
"""Messages one connection may deliver at once before :data:`MESSAGES_PER_S` applies."""
FRAMES_PER_S = 1000.0
"""Frames a second the server reads from one connection (more wait in its socket)."""
MAX_WAITING = 256
"""Controls whose messages may wait on one connection (the dashboard has fewer than 100)."""
BLOCKED_MESSAGES = frozenset({"ShareUrlRequest", "ShareUrlDisconnect", "FileTransferStartUpload",
                              "FileTransferPart"})
"""Client message types dropped: a client must not open viser's public share tunnel or upload."""


class Rejected(ValueError):
    """A client message refused by the guard (the text names the control and the allowed range)."""


# ---------------------------------------------------------------------------------- the guard
@dataclass
class Guard:
    """The validating state of one hardened server (see the module doc)."""

    server: Any
    policy: OriginPolicy
    on_reject: Callable[[str], None] | None = None
    rejections: collections.deque = field(default_factory=lambda: collections.deque(maxlen=REJECTION_LOG))
    counts: collections.Counter = field(default_factory=collections.Counter)
    _last_shown: float = 0.0
    _executor: ThreadPoolExecutor | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    # ............................................................................ bookkeeping
    def note(self, kind: str, text: str, show: bool = False) -> None:
        text = text if len(text) <= MESSAGE_CHARS else text[: MESSAGE_CHARS - 3] + "..."
        with self._lock:
            self.counts[kind] += 1
            self.rejections.append((kind, text))
            now = time.monotonic()
            show = show and self.on_reject is not None and now - self._last_shown >= MESSAGE_INTERVAL_S
            if show:
                self._last_shown = now
                if self._executor is None:
                    self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="calm-viz-guard")
        if show:
            self._executor.submit(self._show, text)

    def _show(self, text: str) -> None:
        try:
            self.on_reject(text)
        except Exception:  # noqa: BLE001 - a broken reporter must not break the guard
            self.counts["report_failed"] += 1

    # ............................................................................. validation
    def check(self, handle, updates) -> Any:
        """The value to apply for a client's ``updates`` to ``handle``, or :class:`Rejected`."""
        from viser import _gui_handles as gh

        state = handle._impl
        props = state.props
        label = str(getattr(props, "label", None) or type(handle).__name__)[:40]
        if not isinstance(updates, dict) or len(updates) != 1 or "value" not in updates:
            keys = sorted(str(k)[:30] for k in updates)[:5] if isinstance(updates, dict) else []
            raise Rejected(f"{label}: a client may set only its value, not {keys or short(updates)}")
        value = updates["value"]
        if state.removed:
            raise Rejected(f"{label} was removed")
        if getattr(props, "disabled", False):
            raise Rejected(f"{label} is disabled now")
        if not getattr(props, "visible", True):
            raise Rejected(f"{label} is hidden now")
        if isinstance(handle, gh.GuiProgressBarHandle):
            raise Rejected(f"{label} is read-only")
        if isinstance(handle, (gh.GuiButtonHandle, gh.GuiCheckboxHandle)):
            if not isinstance(value, bool):
                raise Rejected(f"{label} must be true or false, got {short(value)}")
            return value
        if isinstance(handle, (gh.GuiDropdownHandle, gh.GuiButtonGroupHandle)):
            options = tuple(props.options)
            if not isinstance(value, str) or value not in options:
                shown = ", ".join(options[:12]) + (", ..." if len(options) > 12 else "")
                raise Rejected(f"{label} must be one of its options, got {short(value)} (options: {shown})")
            return value
        if isinstance(handle, (gh.GuiSliderHandle, gh.GuiNumberHandle)):
            return self._number(handle, label, value)
        if isinstance(handle, gh.GuiTextHandle):
            if not isinstance(value, str) or len(value) > TEXT_MAX:
                raise Rejected(f"{label} must be text of at most {TEXT_MAX} characters, got {short(value)}")
            return value
        current = state.value
        if isinstance(current, tuple) and current and all(isinstance(c, (int, float)) for c in current):
            lo, hi = getattr(props, "min", None), getattr(props, "max", None)
            if not isinstance(value, (list, tuple)) or len(value) != len(current):
                raise Rejected(f"{label} must be {len(current)} numbers, got {short(value)}")
            out = []
            for i, v in enumerate(value):
                lo_i = lo[i] if isinstance(lo, tuple) else lo
                hi_i = hi[i] if isinstance(hi, tuple) else hi
                out.append(self._scalar(f"{label}[{i}]", v, isinstance(current[i], int) and not isinstance(current[i], bool),
                                        lo_i, hi_i))
            return tuple(out)
        raise Rejected(f"{label} ({type(handle).__name__}) takes no values from clients")

    def _number(self, handle, label: str, value):
        props = handle._impl.props
        current = handle._impl.value
        integer = isinstance(current, int) and not isinstance(current, bool)
        return self._scalar(label, value, integer, getattr(props, "min", None), getattr(props, "max", None))

    @staticmethod
    def _scalar(label: str, value, integer: bool, lo, hi):
        bound = INT_LIMIT if integer else 1e300
        lo = -bound if lo is None else max(float(lo), -bound)
        hi = bound if hi is None else min(float(hi), bound)
        what = "an integer" if integer else "a finite number"
        rng = f">= {lo:g} and <= {hi:g}" if not integer else f">= {int(lo)} and <= {int(hi)}"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise Rejected(f"{label} must be {what} {rng}, got {short(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            raise Rejected(f"{label} must be {what} {rng}, got {short(value)}")
        if integer:
            if isinstance(value, float) and not value.is_integer():
                raise Rejected(f"{label} must be {what} {rng}, got {short(value)}")
            if not lo <= value <= hi:
                raise Rejected(f"{label} must be {what} {rng}, got {short(value)}")
            return int(value)
        if not lo - 1e-9 * max(1.0, abs(lo)) <= value <= hi + 1e-9 * max(1.0, abs(hi)):  # float round-off
            raise Rejected(f"{label} must be {what} {rng}, got {short(value)}")
        return float(min(max(value, lo), hi))

    # ............................................................................. dispatch
    def wrap_gui_handler(self, original):
        """An async ``GuiUpdateMessage`` handler that validates, then calls viser's ``original``."""
        from viser import _messages

        async def guarded(client_id, message):
            handle = self.server.gui._gui_input_handle_from_uuid.get(message.uuid) \
                if isinstance(getattr(message, "uuid", None), str) else None
            if handle is None:
                self.note("unknown_control", f"update for an unknown control {short(getattr(message, 'uuid', None))}")
                return
            try:
                value = self.check(handle, getattr(message, "updates", None))
            except Rejected as exc:
                self.note("rejected", str(exc), show=True)
                self._snap_back(client_id, handle)
                return
            await original(client_id, _messages.GuiUpdateMessage(message.uuid, {"value": value}))

        guarded.__calm_viz_guard__ = True
        return guarded

    def _snap_back(self, client_id, handle) -> None:
        """Send the control's current value to the client that sent a rejected one."""
        from viser import _messages

        client = self.server.get_clients().get(client_id)
        if client is None:
            return
        value = handle._impl.value
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) > INT_LIMIT:
            return  # never echo an unencodable value
        client._websock_connection.queue_message(_messages.GuiUpdateMessage(handle._impl.uuid, {"value": value}))


# ------------------------------------------------------------------------------ fair clients
class ClientGate:
    """What one connection's messages may cost the others: at most :data:`MESSAGES_PER_S` a second
    (bursts of :data:`MESSAGE_BURST`) reach the dashboard. Beyond that a message waits, and a newer
    one for the same control (the same type and ``uuid``: a slider's next value, the next camera pose)
    replaces it, so the latest value of every control still arrives, in order, and a client that
    sends thousands a second only delays itself. Runs on the server's event loop."""

    def __init__(self, deliver: Callable[[Any], None], rate: float | None = None, burst: int | None = None):
        self.deliver = deliver
        self.rate = MESSAGES_PER_S if rate is None else rate
        self.burst = MESSAGE_BURST if burst is None else burst
        self.tokens = float(self.burst)
        self.frames = float(FRAMES_PER_S)
        self.stamp = time.monotonic()
        self.waiting: dict[tuple, Any] = {}
        """Messages held back, the latest per control, in the order their controls first waited."""
        self._flusher = None

    def _refill(self) -> None:
        now = time.monotonic()
        self.tokens = min(float(self.burst), self.tokens + (now - self.stamp) * self.rate)
        self.frames = min(float(FRAMES_PER_S), self.frames + (now - self.stamp) * FRAMES_PER_S)
        self.stamp = now

    async def pace(self) -> None:
        """Before reading the next frame: wait while this connection has sent more than
        :data:`FRAMES_PER_S` a second (its socket then fills and its sender slows down), so that
        decoding a flood does not hold the event loop."""
        import asyncio
        self._refill()
        while self.frames < 1.0:
            await asyncio.sleep((1.0 - self.frames) / FRAMES_PER_S)
            self._refill()
        self.frames -= 1.0

    def offer(self, message) -> bool:
        """Deliver ``message`` now if the budget allows, else hold it; True if it replaced a held one
        (or was dropped: :data:`MAX_WAITING` controls already wait)."""
        self._refill()
        if not self.waiting and self.tokens >= 1.0:
            self.tokens -= 1.0
            self.deliver(message)
            return False
        uuid = getattr(message, "uuid", None)
        key = (type(message).__name__, uuid if isinstance(uuid, str) else None)
        replaced = key in self.waiting
        if not replaced and len(self.waiting) >= MAX_WAITING:
            return True  # a flood over more controls than a dashboard has: dropped
        self.waiting[key] = message
        if self._flusher is None or self._flusher.done():
            import asyncio
            self._flusher = asyncio.get_running_loop().create_task(self._flush())
        return replaced

    async def _flush(self) -> None:
        import asyncio
        while self.waiting:
            self._refill()
            if self.tokens < 1.0:
                await asyncio.sleep((1.0 - self.tokens) / self.rate)
                continue
            self.tokens -= 1.0
            key = next(iter(self.waiting))
            self.deliver(self.waiting.pop(key))


# ------------------------------------------------------------------------ process-wide patches
_GUARDS: dict[int, tuple[weakref.ref, Guard]] = {}
_PATCH_LOCK = threading.Lock()
_PATCHED = False


def guard_for_port(port: int) -> Guard | None:
    entry = _GUARDS.get(port)
    if entry is None:
        return None
    server = entry[0]()
    if server is None:
        _GUARDS.pop(port, None)
        return None
    return entry[1]


def _guard_for_connection(connection) -> Guard | None:
    try:
        sockname = connection.transport.get_extra_info("sockname")
        return guard_for_port(int(sockname[1]))
    except Exception:  # noqa: BLE001 - no socket name: not one of ours
        return None


def _install_patches() -> None:
    global _PATCHED
    with _PATCH_LOCK:
        if _PATCHED:
            return
        import viser.infra._infra as infra
        from websockets.asyncio.server import ServerConnection

        original_handshake = ServerConnection.handshake
        original_consumer = infra._message_consumer

        async def handshake(self, *args, **kwargs):
            guard = _guard_for_connection(self)
            if guard is not None:
                args = list(args)
                inner = args[0] if args else kwargs.get("process_request")

                def process_request(connection, request):
                    reason = guard.policy.refusal(request.headers)
                    if reason is not None:
                        guard.note("refused", reason)
                        return connection.respond(http.HTTPStatus.FORBIDDEN, f"Forbidden: {reason}\n")
                    return inner(connection, request) if inner is not None else None

                if args:
                    args[0] = process_request
                else:
                    kwargs["process_request"] = process_request
            return await original_handshake(self, *args, **kwargs)

        async def message_consumer(websocket, handle_message, message_class):
            guard = _guard_for_connection(websocket)
            if guard is None:
                return await original_consumer(websocket, handle_message, message_class)
            bad = 0
            gate = ClientGate(handle_message)
            while True:
                await gate.pace()
                raw = await websocket.recv()
                try:
                    if not isinstance(raw, bytes):
                        raise TypeError("a text frame")
                    message = message_class.deserialize(raw)
                except Exception as exc:  # noqa: BLE001 - any undecodable frame is dropped
                    bad += 1
                    guard.note("malformed", f"dropped an undecodable message ({type(exc).__name__})")
                    if bad >= MAX_MALFORMED_PER_CONNECTION:
                        await websocket.close(1008, "too many malformed messages")
                        return
                    continue
                if type(message).__name__ in BLOCKED_MESSAGES:
                    guard.note("blocked", f"dropped a {type(message).__name__} message")
                    continue
                if gate.offer(message):
                    guard.counts["coalesced"] += 1

        ServerConnection.handshake = handshake
        infra._message_consumer = message_consumer
        _PATCHED = True


def protect(server, *, allow_origins: Iterable[str] = ()) -> Guard:
    """Guard ``server`` (a running ``viser.ViserServer``): Origin/Host checks, tolerant frame
    decoding and validated GUI updates. Idempotent; returns the server's :class:`Guard`."""
    from viser import _messages

    port = server.get_port()
    existing = guard_for_port(port)
    if existing is not None and existing.server is server:
        if allow_origins:
            existing.policy = OriginPolicy(server.get_host(), port,
                                           set(existing.policy.allow_origins) | set(allow_origins))
        guard = existing
    else:
        guard = Guard(server, OriginPolicy(server.get_host(), port, allow_origins))
        _install_patches()
        _GUARDS[port] = (weakref.ref(server), guard)
    handlers = server._websock_server._incoming_handlers.setdefault(_messages.GuiUpdateMessage, [])
    for i, cb in enumerate(handlers):
        if not getattr(cb, "__calm_viz_guard__", False) and cb == server.gui._handle_gui_updates:
            handlers[i] = guard.wrap_gui_handler(cb)
    return guard


def harden(server, dashboard=None, *, allow_origins: Iterable[str] = ()) -> Guard:
    """:func:`protect` ``server`` and show the guard's rejections in the dashboard's message line.
    (The Seed box is text: the dashboard parses it itself, :func:`calm_viz.app.views.parse_seed`.)"""
    guard = protect(server, allow_origins=allow_origins)
    if dashboard is not None:
        show = getattr(dashboard, "show_message", None)
        if show is not None:
            guard.on_reject = lambda text: show(text, "warning")
    return guard
