"""A minimal viser client for the tests: msgpack frames out (``{"type": "GuiUpdateMessage", "uuid",
"updates"}``), zstd-compressed msgpack windows in (``viser/infra/_infra.py``, ``_message_producer``). It
registers by sending a camera message, as the browser does. Needs only viser's own dependencies
(msgspec, zstandard, websockets), so it talks to any dashboard, an installed wheel's included."""

from __future__ import annotations

import collections
import threading

import msgspec  # viser depends on msgspec and zstandard: hard dependencies, not skips
import viser
import zstandard
from websockets.sync.client import connect

CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 3.0], "fov": 1.0,
          "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800, "look_at": [0.0, 0.0, 0.0],
          "up_direction": [0.0, 0.0, 1.0]}
TEXT_KEYS = ("content", "_markdown")
"""Where a markdown element's text travels (viser sends the processed ``_markdown``)."""


class Client:
    """A websocket client speaking viser's wire format; keeps the GUI updates it receives and every
    markdown text it is shown (as created and as updated)."""

    def __init__(self, port: int, origin: str | None = "auto"):
        if origin == "auto":
            origin = f"http://127.0.0.1:{port}"
        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                          origin=origin, compression=None, max_size=None, open_timeout=10)
        self.updates: collections.deque = collections.deque(maxlen=20000)
        self.texts: collections.deque = collections.deque(maxlen=20000)
        self.received = threading.Condition()
        self.closed = threading.Event()
        self._dec = zstandard.ZstdDecompressor()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()
        self.send(CAMERA)

    def _read(self):
        try:
            for frame in self.ws:
                n = int.from_bytes(frame[:8], "little")
                m = int.from_bytes(frame[8:16], "little")
                doc = msgspec.msgpack.decode(self._dec.decompress(frame[16:16 + m], max_output_size=n))
                with self.received:
                    for msg in doc["messages"]:
                        self._keep(msg)
                    self.received.notify_all()
        except Exception:  # noqa: BLE001 - closed
            pass
        finally:
            self.closed.set()
            with self.received:
                self.received.notify_all()

    def _keep(self, msg: dict) -> None:
        fields = {}
        if msg.get("type") == "GuiUpdateMessage":
            self.updates.append((msg["uuid"], msg["updates"]))
            fields = msg["updates"]
        elif msg.get("type") == "GuiMarkdownMessage":
            fields = msg.get("props") or {}
        self.texts.extend(v for k, v in fields.items() if k in TEXT_KEYS and isinstance(v, str))

    def wait_text(self, needle: str, timeout: float) -> str:
        """The first markdown text (shown so far or next) that contains ``needle``; AssertionError with
        the texts seen if none does within ``timeout`` seconds or the connection closes."""
        def found():
            return next((t for t in list(self.texts) if needle in t), None) or (self.closed.is_set() or None)

        with self.received:
            hit = self.received.wait_for(found, timeout)
        if not isinstance(hit, str):
            raise AssertionError(f"no dashboard text contains {needle!r}; seen: {list(self.texts)[-5:]}")
        return hit

    def send(self, msg) -> None:
        self.ws.send(msg if isinstance(msg, (bytes, str)) else msgspec.msgpack.encode(msg))

    def set(self, handle, value=None, **updates) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid,
                   "updates": updates if updates else {"value": value}})

    def values_for(self, handle) -> list:
        return [u["value"] for uuid, u in list(self.updates) if uuid == handle._impl.uuid and "value" in u]

    def close(self) -> None:
        self.ws.close()
        self._thread.join(5)
