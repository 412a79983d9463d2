"""The dashboard's memory over a long session (issue 21's soak): does it plateau?

    python benchmarks/memory_soak.py                       # 5 rounds of 1000 control updates + 50 connections
    python benchmarks/memory_soak.py --rounds 3 --updates 200 --connections 10

One process runs the dashboard exactly as ``calm-viz serve`` does (``calm_viz.app.server.serve``:
pendulum-2mode, replay on, auto-train on, the shipped pretrained pairs). Each round sends
``--updates`` control changes over one websocket, as a browser does (lambda slider moves to a new
value each time, weight moves, seed changes, flips, replay frames, every few a scenario switch), at
``--rate`` changes a second, waits until the job thread is idle, then opens and closes
``--connections`` more websockets; then it reads the process's resident memory (after a garbage
collection). It prints one line per round and the growth from round 1 to the last (goal: within
:data:`GOAL_MB`), with what the dashboard's caches hold (:class:`calm_viz.caches.BoundedCache`).
"""

from __future__ import annotations

import argparse
import gc
import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

GOAL_MB = 100.0
"""Memory must stay within this many MB of round 1's over the soak."""
SCENARIOS = ("pendulum-2mode", "vdp-2mode", "pendulum-2mode", "boeing747-2mode")


def connect(port: int):
    """A websocket as the browser opens it (viser's subprotocol, this page's Origin), registered by
    a camera message; nothing is read (the server's sends are dropped with the connection)."""
    import msgspec
    import viser
    from websockets.sync.client import connect as ws_connect

    ws = ws_connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                    origin=f"http://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=30,
                    ping_interval=None)  # nothing is read: no keepalive to time out
    ws.send(msgspec.msgpack.encode({
        "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 3.0], "fov": 1.0,
        "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800, "look_at": [0.0, 0.0, 0.0],
        "up_direction": [0.0, 0.0, 1.0]}))
    return ws


def update(ws, handle, value) -> None:
    import msgspec

    ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid,
                                    "updates": {"value": value}}))


def control_change(dash, ws, rng: random.Random, i: int) -> None:
    """One control change, as a user makes them: mostly lambda, then weights, seeds, flips, frames."""
    roll = rng.random()
    if i % 200 == 199:
        update(ws, dash.gui_scenario, SCENARIOS[(i // 200) % len(SCENARIOS)])
    elif roll < 0.55:
        update(ws, dash.gui_lambda, round(rng.uniform(0.0, float(dash.gui_lambda.max)), 3))
    elif roll < 0.75:
        update(ws, dash.gui_weights[0], round(rng.uniform(0.05, 0.95), 2))
    elif roll < 0.85:
        update(ws, dash.gui_seed, str(rng.randrange(0, 2 ** 32)))
    elif roll < 0.9:
        update(ws, dash.gui_flip, True)
    else:
        update(ws, dash.gui_frame, rng.randrange(0, int(dash.gui_frame.max) + 1))


def wait_settled(dash, server, timeout: float = 60.0) -> None:
    """Until the server has dropped every closed connection and the job thread has run its idle
    hook (the heap trim) since its last request."""
    deadline = time.monotonic() + timeout
    while server.get_clients() or not (dash.worker.wait_idle(0.1) and dash.worker.idle_done):
        if time.monotonic() > deadline:
            raise RuntimeError("the dashboard did not settle")
        time.sleep(0.05)


def cache_report(dash) -> str:
    ev = dash.session.evaluator.cache
    held = getattr(ev, "bytes", None)
    return f"rollout cache {len(ev)} entries" + ("" if held is None else f" {held / 2 ** 20:.0f} MB")


def soak(rounds: int = 5, updates: int = 1000, connections: int = 50, rate: float = 50.0, seed: int = 0,
         session_kw: dict | None = None, quiet: bool = False) -> list[float]:
    """Run the soak; the resident memory (MB) after each round."""
    from calm_viz.app.server import serve
    from calm_viz.caches import resident_mb

    server, dash = serve("127.0.0.1", 0, "pendulum-2mode", block=False, session_kw=session_kw)
    port = server.get_port()
    rng = random.Random(seed)
    out = []
    try:
        assert dash.worker.wait_idle(600)
        for r in range(rounds):
            t0 = time.perf_counter()
            ws = connect(port)
            for i in range(updates):
                control_change(dash, ws, rng, i)
                time.sleep(1.0 / rate)
            ws.close()
            if not dash.worker.wait_idle(900):
                raise RuntimeError("the job thread did not become idle within 900 s")
            for _ in range(connections):
                connect(port).close()
            wait_settled(dash, server)
            gc.collect()
            out.append(resident_mb())
            if not quiet:
                print(f"round {r + 1}: {out[-1]:7.0f} MB resident after {updates} updates + {connections} connections "
                      f"({time.perf_counter() - t0:.0f} s; {cache_report(dash)}; {len(dash.session.runs.all())} runs, "
                      f"{len(server.get_clients())} clients)", flush=True)
    finally:
        dash.close()
        server.stop()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--connections", type=int, default=50)
    p.add_argument("--rate", type=float, default=50.0, help="control changes a second")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rss = soak(args.rounds, args.updates, args.connections, args.rate)
    growth = max(rss) - rss[0]
    verdict = "ok" if growth <= GOAL_MB else "FAIL"
    print(f"growth from round 1: {growth:+.0f} MB (max {max(rss):.0f} MB; goal within {GOAL_MB:g} MB): {verdict}")
    if args.json:
        print(json.dumps({"rss_mb": rss, "growth_mb": growth}))
    return 0 if growth <= GOAL_MB else 1


if __name__ == "__main__":
    raise SystemExit(main())
