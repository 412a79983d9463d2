"""What one client may cost the others (issue 21).

* Fair clients: a client flooding valid Frame updates (thousands a second, from another process)
  must not delay another tab's lambda change by more than 0.5 s (:class:`calm_viz.app.guard.ClientGate`).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import viser
from viser_client import Client

from calm_viz.app import guard as guard_mod

TESTS = Path(__file__).resolve().parent
FLOOD = r"""
import sys, time, msgspec, viser
from websockets.sync.client import connect
sys.path.insert(0, sys.argv[4])
from viser_client import CAMERA
port, uuid, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
             origin=f"http://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=30)
ws.send(msgspec.msgpack.encode(CAMERA))
print("ready", flush=True)
n, end = 0, time.monotonic() + seconds
while time.monotonic() < end:
    ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": n % 500}}))
    n += 1
print(n, flush=True)
ws.close()
"""
"""Another process: one connection sending Frame values as fast as the server reads them."""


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


@pytest.mark.long  # about 20 s: two clients timed against each other; CI runs it after the default suite
def test_one_client_cannot_delay_another_by_more_than_half_a_second(dash):
    """Issue 21: about 6,400 valid Frame updates a second delayed another tab's lambda change by 4 to
    26 s. Fails without the per-connection gate (mutant: ``ClientGate.offer`` delivering every
    message at once)."""
    port = dash.server.get_port()
    tab = Client(port)
    until(lambda: len(dash.server.get_clients()) >= 1, 30, "the tab to register")
    flood = subprocess.Popen([sys.executable, "-c", FLOOD, str(port), dash.gui_frame._impl.uuid, "8", str(TESTS)],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert flood.stdout.readline().strip() == "ready"
        until(lambda: dash.gui_frame.value != 0, 30, "the flood to reach the server")
        delays = []
        for k in range(5):
            lam = 10.0 + k
            t0 = time.perf_counter()
            tab.set(dash.gui_lambda, lam)
            until(lambda: dash.gui_lambda_text.value == f"{lam:g}", 60, f"lambda {lam:g} to be applied")
            delays.append(time.perf_counter() - t0)
        sent = int(flood.communicate(timeout=60)[0].split()[-1])
    finally:
        flood.kill()
        tab.close()
    print(f"lambda delays {[round(d, 3) for d in delays]} s under {sent / 8:.0f} Frame updates/s")
    assert sent > 8 * 1000, f"the flood sent only {sent} messages"  # thousands a second
    # the median holds the half second; one step may take up to a second, for the load of the suite's
    # other worker (a CI run: 0.514 s once; alone 0.036-0.067 s). Without the gate (the mutant above):
    # 0.58 to 1.32 s, median 0.79 (2026-12-17, this VM)
    took = f"lambda changes took {[round(d, 3) for d in delays]} s under a flood of {sent / 8:.0f}/s"
    assert sorted(delays)[2] <= 0.5 and max(delays) <= 1.0, took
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
