"""What one client may cost the others, and how the server starts (issue 21).

* Fair clients: a client flooding valid Frame updates (thousands a second, from another process)
  must not delay another tab's lambda change by more than 0.5 s (:class:`calm_viz.app.guard.ClientGate`).
* ``serve --host '[::1]'`` hung with no output (viser tried 1000 ports on an address it cannot bind
  and waited forever); it serves, as ``::1`` does.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import msgspec
import pytest
import viser
from websockets.sync.client import connect

from calm_viz.app import guard as guard_mod

FLOOD = r"""
import sys, time, msgspec, viser
from websockets.sync.client import connect
port, uuid, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
             origin=f"http://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=30)
ws.send(msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1.0, 0, 0, 0], "position": [0, 0, 3.0],
        "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800, "look_at": [0, 0, 0],
        "up_direction": [0, 0, 1.0]}))
print("ready", flush=True)
n, end = 0, time.monotonic() + seconds
while time.monotonic() < end:
    ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": n % 500}}))
    n += 1
print(n, flush=True)
ws.close()
"""


def open_tab(port: int):
    ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                 origin=f"http://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=30)
    ws.send(msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1.0, 0, 0, 0], "position": [0, 0, 3.0],
                                    "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 600,
                                    "image_width": 800, "look_at": [0, 0, 0], "up_direction": [0, 0, 1.0]}))
    drain = threading.Thread(target=lambda: [None for _ in ws], daemon=True)  # read what the server sends
    drain.start()
    return ws


def until(pred, timeout: float, what: str) -> float:
    """Seconds until ``pred()`` holds (polled); AssertionError after ``timeout``."""
    t0 = time.perf_counter()
    while not pred():
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.002)
    return time.perf_counter() - t0


@pytest.fixture(scope="module")
def dash():
    from calm_viz.app.server import Dashboard
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    d = Dashboard(server, "pendulum-2mode", autoplay=False, auto_train=False,
                  session_kw=dict(quick_episodes=8, full_episodes=16, full_delay=0.0))
    assert d.worker.wait_idle(120)
    yield d
    d.close()
    server.stop()


def test_one_client_cannot_delay_another_by_more_than_half_a_second(dash):
    """Issue 21: about 6,400 valid Frame updates a second delayed another tab's lambda change by 4 to
    26 s. Fails without the per-connection gate (mutant: ``ClientGate.offer`` delivering every
    message at once)."""
    port = dash.server.get_port()
    tab = open_tab(port)
    until(lambda: len(dash.server.get_clients()) >= 1, 30, "the tab to register")
    flood = subprocess.Popen([sys.executable, "-c", FLOOD, str(port), dash.gui_frame._impl.uuid, "8"],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert flood.stdout.readline().strip() == "ready"
        until(lambda: dash.gui_frame.value != 0, 30, "the flood to reach the server")
        delays = []
        for k in range(5):
            lam = 10.0 + k
            t0 = time.perf_counter()
            tab.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": dash.gui_lambda._impl.uuid,
                                             "updates": {"value": lam}}))
            until(lambda: dash.gui_lambda_text.value == f"{lam:g}", 60, f"lambda {lam:g} to be applied")
            delays.append(time.perf_counter() - t0)
        sent = int(flood.communicate(timeout=60)[0].split()[-1])
    finally:
        flood.kill()
        tab.close()
    print(f"lambda delays {[round(d, 3) for d in delays]} s under {sent / 8:.0f} Frame updates/s")
    assert sent > 8 * 1000, f"the flood sent only {sent} messages"  # thousands a second
    assert max(delays) <= 0.5, f"lambda changes took {[round(d, 3) for d in delays]} s under a flood of {sent / 8:.0f}/s"
    assert guard_mod.guard_for_port(port).counts["coalesced"] > 0


def test_the_gate_delivers_the_latest_value_of_each_control_in_order():
    """Within the budget every message is delivered at once; beyond it, the latest value per control,
    in the order the controls first waited."""
    import asyncio
    from types import SimpleNamespace

    got = []

    async def run():
        gate = guard_mod.ClientGate(got.append, rate=1000.0, burst=2)
        msgs = [SimpleNamespace(uuid=u, v=v) for u, v in (("a", 1), ("b", 1), ("a", 2), ("c", 1), ("a", 3), ("b", 2))]
        replaced = [gate.offer(m) for m in msgs]
        await gate._flusher
        return replaced
    replaced = asyncio.run(run())
    assert [(m.uuid, m.v) for m in got] == [("a", 1), ("b", 1), ("a", 3), ("c", 1), ("b", 2)]
    assert replaced == [False, False, False, False, True, False]


def test_serve_takes_an_ipv6_address_in_brackets(capsys, monkeypatch):
    """Issue 21: ``serve --host '[::1]'`` hung with no output. Fails if the brackets reach viser
    (mutant: ``check_bind_host`` returning the host as given)."""
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
    except OSError:
        pytest.skip("::1 is not available here")
    import calm_viz.app.server as server_mod

    class Stub:
        def __init__(self, server, scenario, **kw):
            self.server = server

        def close(self):
            pass
    monkeypatch.setattr(server_mod, "Dashboard", Stub)
    out = {}
    thread = threading.Thread(target=lambda: out.update(served=server_mod.serve("[::1]", 0, "vdp-2mode", block=False)),
                              daemon=True)
    thread.start()
    thread.join(60)
    assert not thread.is_alive(), "serve('[::1]') did not return within 60 s"
    server, d = out["served"]
    try:
        port = server.get_port()
        assert f"http://[::1]:{port}/" in capsys.readouterr().out
        with socket.create_connection(("::1", port), timeout=5) as s:
            s.sendall(f"GET / HTTP/1.1\r\nHost: [::1]:{port}\r\n\r\n".encode())
            assert s.recv(100).startswith(b"HTTP/1.1 200")
    finally:
        d.close()
        server.stop()
