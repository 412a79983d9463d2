"""Arrow keys on the dashboard's sliders and tabs move those controls only, not the 3-D camera.

viser 1.1.1's client moves the camera with W/A/S/D/Q/E and the arrow keys pressed anywhere in the page
except in a form field (``input``, ``textarea``, ``select``: its ``isFormElement``). Its sliders and tabs
are not form fields (``role="slider"`` and ``role="tab"`` elements), so ArrowRight on the lambda slider
both stepped lambda and turned the 3-D view, and each press woke the scene's render loop for a quarter
of a second. In a browser without a GPU (software WebGL, composited in software) every frame of the
scene blocks the page's main thread for about 50 ms while it is read back: a lambda step drew four such
frames while its plots were waiting to be drawn (a Chromium trace of one step, replay off).

:data:`SCRIPT` stops those keys at ``document.body`` when they come from a slider or a tab: the control
has handled the key by then (React's listeners sit on its root, inside the body), and viser's camera
listener on ``document`` never sees it. Keys pressed anywhere else (the 3-D view, the page) still move
the camera.
"""

from __future__ import annotations

CONTROLS = '[role="slider"], [role="tab"]'
"""The elements whose keys stay theirs."""
CAMERA_KEYS = ("KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE", "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight")
"""viser's camera keys (``event.code``; its ``CAMERA_MOVEMENT_KEYS``)."""
SCRIPT = """(() => {
  if (window.__calmVizKeys) return;
  window.__calmVizKeys = true;
  const keys = new Set(KEYS_JSON);
  document.body.addEventListener("keydown", (event) => {
    if (keys.has(event.code) && event.target instanceof Element && event.target.closest(CONTROLS_JSON))
      event.stopPropagation();
  });
})();"""


def keep_keys_in_controls(server) -> None:
    """Send :data:`SCRIPT` to every tab of ``server`` (viser replays it to each new one)."""
    import json

    from viser import _messages

    source = SCRIPT.replace("KEYS_JSON", json.dumps(list(CAMERA_KEYS))).replace("CONTROLS_JSON", json.dumps(CONTROLS))
    server.gui._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))
