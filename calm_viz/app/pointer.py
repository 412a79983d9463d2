"""The replay holds while a tab's pointer is on the controls or the plots, off the 3-D scene.

Without a GPU, each replay frame keeps the browser's software WebGL rendering for a quarter second, and
every frame blocks the page's main thread for 30-50 ms (:mod:`calm_viz.app.keys`). At the replay's 6
frames a second that is all the time, so a control used while the replay plays answered later: a lambda
step took 0.33-0.45 s against 0.20 s with the replay held (``benchmarks/dashboard.py``). A user coming
back from watching moves the pointer to the controls first; from then on the replay holds, and by the
time of the click or key the scene has stopped drawing.

:data:`SCRIPT` (sent to every tab, as the plotly loader is) tells the server over plain HTTP
(``GET`` :data:`ROUTE` ``?on=1`` / ``?on=0``, through :func:`calm_viz.app.assets.add_route`, so the
dashboard's Host/Origin policy applies) when the pointer moves off the scene onto the page's panels, and
renews that every RENEW_MS while it stays there: :meth:`calm_viz.app.scene.SystemScene.pointer_hold`
holds the replay for ``POINTER_HOLD_S`` from each word. When the pointer moves onto the scene, leaves
the window, or the tab is hidden, it says so and the replay goes on.
"""

from __future__ import annotations

import http
import json

ROUTE = "/calm-viz/pointer"
RENEW_MS = 1000
"""How often a tab renews its word while the pointer stays on the panels (the hold lasts POINTER_HOLD_S)."""
SCRIPT = """(() => {
  if (window.__calmVizPointer) return;
  window.__calmVizPointer = true;
  let on = null, timer = null;
  const tell = (value) => fetch(ROUTE_JSON + (value ? "?on=1" : "?on=0"), { cache: "no-store" }).catch(() => {});
  const scene = (el) => el instanceof Element && el.closest("canvas") !== null && el.closest(".js-plotly-plot") === null;
  const set = (value) => {
    if (value === on) return;
    on = value;
    tell(value);
    clearInterval(timer);
    timer = value ? setInterval(() => tell(true), RENEW_MS_JSON) : null;
  };
  document.addEventListener("pointerover", (event) => set(!scene(event.target)), true);
  document.addEventListener("pointerout", (event) => { if (event.relatedTarget === null) set(false); }, true);
  document.addEventListener("visibilitychange", () => { if (document.hidden) set(false); });
})();"""


def respond(on_hold):
    """The route's handler: ``on_hold(True | False)`` for ``?on=1`` / ``?on=0``; 204, or 400 otherwise."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    def handler(request, query: str):
        if query not in ("on=1", "on=0"):
            body = b"expected ?on=1 or ?on=0\n"
            return Response(http.HTTPStatus.BAD_REQUEST, "Bad Request",
                            Headers({"Content-Type": "text/plain", "Content-Length": str(len(body)),
                                     "Connection": "close"}), body)
        on_hold(query == "on=1")
        # Connection: close, or the browser sends the next word on this connection, where the websockets
        # server reads no second request (the renewals then hung and the hold lapsed)
        return Response(http.HTTPStatus.NO_CONTENT, "No Content",
                        Headers({"Cache-Control": "no-store", "Connection": "close"}), b"")
    return handler


def hold_replay_on_panels(server, on_hold) -> bool:
    """Serve :data:`ROUTE` for ``server`` and send :data:`SCRIPT` to every tab (viser replays it to each
    new one); ``on_hold(bool)`` is called from the server's network thread, so it must only set state.
    False (and nothing sent) where the route cannot be served (another viser)."""
    from viser import _messages

    from .assets import add_route

    if not add_route(server, ROUTE, respond(on_hold)):
        return False
    source = SCRIPT.replace("ROUTE_JSON", json.dumps(ROUTE)).replace("RENEW_MS_JSON", str(RENEW_MS))
    server.gui._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))
    return True
