"""plotly.js for the dashboard's pages: served once over plain, cacheable HTTP instead of the websocket.

viser 1.1.1 sends ``plotly.min.js`` (4.8 MB) as a websocket message to every tab before any figure, so a
page is not interactive until it has arrived and been evaluated, and a second tab or a reload gets it
again. :func:`serve_plotly` instead

* answers ``GET`` :data:`ROUTE` (the plotly version is in the name) on the dashboard's own port with the
  file, gzipped when the browser accepts it, ``Cache-Control: public, max-age=31536000, immutable`` and
  an ``ETag`` (a reload gets it from the browser's cache);
* tells viser that plotly.js has been sent and sends instead :data:`LOADER`, a short script that loads
  it asynchronously: the controls are usable at once; figures that arrive before plotly is loaded are
  kept (the latest per plot) and drawn when it is. It also draws a plot in a hidden tab only when the
  tab is shown (from the latest figure): a settings change redraws the visible plot alone, where a
  hidden trajectory plot took 70-200 ms of the browser's main thread first (measured on a lambda step).

What upstream lacks: viser has no hook to serve a file of our own; its HTTP handler is the
``process_request`` of the ``websockets`` server that its background thread starts. That server is
found in the frame of viser's serving coroutine (:func:`_websockets_server`) and its
``process_request`` wrapped: requests for :data:`ROUTE` are answered here, every other goes to viser's.
Requests pass the dashboard's Host/Origin policy first (:mod:`calm_viz.app.guard` checks every handshake
before ``process_request`` runs). Where the server cannot be found (another viser), nothing changes:
viser sends plotly.js over the websocket as before.
"""

from __future__ import annotations

import asyncio
import gzip
import hashlib
import http
import json
from functools import lru_cache
from pathlib import Path

import plotly

PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
ROUTE = f"/calm-viz/plotly-{plotly.__version__}.min.js"
CACHE_CONTROL = "public, max-age=31536000, immutable"
LOADER = """(() => {
  if (window.__calmVizPlotly) return;
  window.__calmVizPlotly = "loading";
  const pending = new Map();  // plot div -> the latest Plotly.react arguments
  const later = new Proxy(function () {}, {
    get: (target, name) => name === "then" ? undefined : later,
    apply: (target, self, args) => {
      if (args[0] instanceof Element) pending.set(args[0], args.slice(1));
      return Promise.resolve(args[0]);
    },
  });
  window.Plotly = later;
  const script = document.createElement("script");
  script.src = ROUTE_JSON;
  script.onload = () => {
    window.__calmVizPlotly = "loaded";
    window.__calmVizPlotlyAt = performance.now();
    // a plot in a hidden tab is drawn when it is shown, from the latest figure sent meanwhile
    const react = window.Plotly.react.bind(window.Plotly), hidden = new Map();
    const shown = new ResizeObserver((entries) => {
      for (const { target } of entries) {
        if (target.offsetWidth > 0 && hidden.has(target)) {
          const args = hidden.get(target);
          hidden.delete(target);
          shown.unobserve(target);
          react(target, ...args);
        }
      }
    });
    window.Plotly.react = (gd, ...args) => {
      if (gd instanceof Element && gd.offsetWidth === 0 && gd.offsetHeight === 0) {
        hidden.set(gd, args);
        shown.observe(gd);
        return Promise.resolve(gd);
      }
      hidden.delete(gd);
      return react(gd, ...args);
    };
    for (const [gd, args] of pending) if (gd.isConnected) window.Plotly.react(gd, ...args);
    pending.clear();
  };
  script.onerror = () => { window.__calmVizPlotly = "failed"; };
  document.head.appendChild(script);
})();"""
"""Loads plotly.js from :data:`ROUTE`; until it has loaded, ``Plotly.react`` calls (the only ones viser's
client makes) are kept per plot and replayed; then ``Plotly.react`` on a hidden plot waits until it is
shown."""


@lru_cache(maxsize=1)
def _payload() -> tuple[bytes, bytes, str]:
    """(plain, gzipped, ETag) of plotly.min.js, read and compressed once per process."""
    raw = PLOTLY_JS.read_bytes()
    return raw, gzip.compress(raw, compresslevel=6), '"' + hashlib.sha256(raw).hexdigest()[:32] + '"'


def response(request_headers):
    """The HTTP response to a request for :data:`ROUTE` with ``request_headers``."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    raw, packed, etag = _payload()
    headers = Headers({"Cache-Control": CACHE_CONTROL, "ETag": etag})
    if request_headers.get("If-None-Match") == etag:
        return Response(http.HTTPStatus.NOT_MODIFIED, "Not Modified", headers, b"")
    use_gzip = "gzip" in request_headers.get("Accept-Encoding", "")
    body = packed if use_gzip else raw
    headers.update({"Content-Type": "application/javascript; charset=utf-8", "Content-Length": str(len(body)),
                    "Content-Encoding": "gzip" if use_gzip else "identity"})
    return Response(http.HTTPStatus.OK, "OK", headers, body)


def _websockets_server(server, timeout: float = 5.0):
    """The ``websockets`` server behind a running ``viser.ViserServer`` (None if not found)."""
    ws = getattr(server, "_websock_server", None)
    loop = getattr(ws, "_background_event_loop", None)
    if loop is None or not loop.is_running():
        return None

    async def find():
        for task in asyncio.all_tasks():
            frame = getattr(task.get_coro(), "cr_frame", None)
            found = frame.f_locals.get("serve_future") if frame is not None else None
            if found is not None and hasattr(found, "process_request"):
                return found
        return None
    try:
        return asyncio.run_coroutine_threadsafe(find(), loop).result(timeout)
    except Exception:  # noqa: BLE001 - another viser: keep its own delivery
        return None


def add_route(server, path: str, respond) -> bool:
    """Answer HTTP ``GET path`` on ``server``'s own port with ``respond(request, query)`` (a
    ``websockets`` Response; ``query`` the text after ``?``). True if done, False where the
    ``websockets`` server cannot be found (another viser). Every request passes the dashboard's
    Host/Origin policy first (see the module docstring)."""
    ws = _websockets_server(server)
    if ws is None:
        return False
    routes = getattr(ws, "_calm_viz_routes", None)
    if routes is None:
        routes = ws._calm_viz_routes = {}
        inner = ws.process_request

        def process_request(connection, request):
            where, _, query = request.path.partition("?")
            handler = routes.get(where)
            if handler is not None and request.headers.get("Upgrade") != "websocket":
                return handler(request, query)
            return inner(connection, request) if inner is not None else None
        ws.process_request = process_request
    routes[path] = respond
    return True


def serve_plotly(server) -> bool:
    """Serve plotly.js over HTTP for ``server`` (call before its first ``add_plotly``); True if done,
    False if viser keeps sending it over the websocket (see the module docstring)."""
    from viser import _messages

    gui = server.gui
    if getattr(gui, "_setup_plotly_js", True) or not add_route(server, ROUTE, lambda request, _: response(request.headers)):
        return False
    gui._setup_plotly_js = True  # viser: plotly.js "was sent"; the loader fetches it instead
    gui._websock_interface.queue_message(_messages.RunJavascriptMessage(
        source=LOADER.replace("ROUTE_JSON", json.dumps(ROUTE))))
    return True
