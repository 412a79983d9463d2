"""The dashboard against hostile and careless clients, over a real websocket (calm_viz.app.guard),
with the minimal viser client of tests/viser_client.py."""

from __future__ import annotations

import base64
import collections
import os
import socket
import threading
import time

import pytest

import msgspec  # viser depends on msgspec and zstandard: hard dependencies, not skips
import viser
from conditions import drain_callbacks, wait_for
from viser_client import CAMERA, Client

from calm_viz.app import guard as guard_mod  # noqa: E402
from calm_viz.caches import resident_mb  # noqa: E402
from calm_viz.config import SEED_MAX  # noqa: E402
from calm_viz.app.guard import REJECTION_LOG  # noqa: E402
from calm_viz.app.hosts import OriginPolicy, check_bind_host, display_url, normalize_origin  # noqa: E402

FAST = dict(quick_episodes=8, full_episodes=16, quick_front_episodes=4, full_front_episodes=4, full_delay=0.0)

def handshake_status(port: int, headers: dict, path: str = "/", upgrade: bool = True) -> int:
    """Send a raw HTTP request (a websocket upgrade by default) and return the status code."""
    lines = [f"GET {path} HTTP/1.1", *(f"{k}: {v}" for k, v in headers.items())]
    if upgrade:
        key = base64.b64encode(os.urandom(16)).decode()
        lines += ["Upgrade: websocket", "Connection: Upgrade", f"Sec-WebSocket-Key: {key}",
                  "Sec-WebSocket-Version: 13", f"Sec-WebSocket-Protocol: viser-v{viser.__version__}"]
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        head = s.recv(4096)
    return int(head.split(b"\r\n", 1)[0].split()[1])


def small_kw() -> dict:
    """Dashboard keywords for small, quiet evaluations (only those this version accepts)."""
    import inspect

    from calm_viz.app.server import Dashboard
    from calm_viz.app.session import Session
    accepted = inspect.signature(Session.__init__).parameters
    kw = {"autoplay": False, "session_kw": {k: v for k, v in FAST.items() if k in accepted}}
    if "auto_train" in inspect.signature(Dashboard.__init__).parameters:
        kw["auto_train"] = False
    return kw


@pytest.fixture(scope="module")
def dash():
    from calm_viz.app.server import Dashboard
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    d = Dashboard(server, "vdp-2mode", **small_kw())
    assert d.worker.wait_idle(60)
    yield d
    d.close()
    server.stop()


@pytest.fixture
def client(dash):
    before = set(dash.server.get_clients())
    c = Client(dash.server.get_port())
    wait_for(lambda: set(dash.server.get_clients()) - before, what="the client to register")
    yield c
    c.close()


def settle(d):
    """Every client message the server has read so far has reached the dashboard, and its work is done."""
    drain_callbacks(d.server)
    assert d.worker.wait_idle(60)


def cached_mb(d) -> float:
    """What the dashboard's bounded caches hold (each within its own byte budget), in MB."""
    from calm_viz import baselines, pretrained
    s = d.session
    stores = (s._pairs, s._bound_pairs.store, s._standins.store, s._refined.store, s.evaluator.cache.store,
              baselines._FITS.store, pretrained._PARSED)
    return sum(c.bytes for c in stores) / 2 ** 20


def values_kept(lo: int, hi: int) -> int:
    """Strings and byte strings of ``lo`` to ``hi`` characters held by any object the garbage collector
    tracks (every list, deque, class instance ...), frames aside (a test's own locals), or by a dict or
    tuple such an object holds (CPython does not track a dict or tuple of strings and numbers)."""
    import gc
    import warnings
    gc.collect()
    with warnings.catch_warnings():  # some objects warn when looked at (torch.distributed.reduce_op)
        warnings.simplefilter("ignore")
        return _count_kept(gc.get_objects(), lo, hi)


def _count_kept(objects, lo: int, hi: int) -> int:
    import gc
    import types
    seen, count = set(), 0
    for holder in objects:
        if isinstance(holder, types.FrameType):
            continue
        todo = list(gc.get_referents(holder))
        while todo:
            v = todo.pop()
            if isinstance(v, (str, bytes, bytearray)):
                if lo <= len(v) <= hi and id(v) not in seen:
                    seen.add(id(v))
                    count += 1
            elif isinstance(v, (dict, tuple)) and not gc.is_tracked(v):
                todo.extend(v.values() if isinstance(v, dict) else v)
    return count


def trimmed(d):
    """Settled, and the job thread has handed freed memory back to the OS (its idle trim has run)."""
    settle(d)
    wait_for(lambda: d.worker.idle_done, what="the job thread's idle trim")


def rejected_with_snap_back(d, c, handle, value=None, raw=None, **updates):
    """Send a bad update; the control keeps its value, the sender gets it back, a message is kept."""
    before = handle.value
    seen = len(c.values_for(handle))
    count = d_guard(d).counts["rejected"]
    if raw is not None:
        c.send({"type": "GuiUpdateMessage", "uuid": handle._impl.uuid, "updates": raw})
    else:
        c.set(handle, value, **updates)
    wait_for(lambda: len(c.values_for(handle)) > seen, what=f"the snap-back of {getattr(handle._impl.props, 'label', type(handle).__name__)}")
    assert c.values_for(handle)[-1] == before
    assert handle.value == before
    assert d_guard(d).counts["rejected"] == count + 1
    return d_guard(d).rejections[-1][1]


def d_guard(d):
    return guard_mod.guard_for_port(d.server.get_port())


# ------------------------------------------------------------------------------------------ values
def is_text(handle) -> bool:
    return isinstance(handle, viser._gui_handles.GuiTextHandle)


def seed_value(dash, v: int):
    """A valid seed as the Seed control takes it (an int for a number box, text for a text box)."""
    return str(v) if is_text(dash.gui_seed) else v


def refused_and_kept(d, c, handle, value):
    """Send ``value``; the guard or the dashboard refuses it: the control keeps its value, and the
    sender is told so (a snap-back from the guard, or the dashboard's revert)."""
    before = handle.value
    seen = len(c.values_for(handle))
    c.set(handle, value)
    wait_for(lambda: len(c.values_for(handle)) > seen and c.values_for(handle)[-1] == before and handle.value == before,
             what=f"{value!r} refused")
    drain_callbacks(d.server)  # had it got through, its callbacks would have run by now
    assert handle.value == before


def test_huge_seeds_are_refused_and_every_client_stays_connected(dash, client):
    other = Client(dash.server.get_port())
    seed = dash.gui_seed
    try:
        bad = [1e300, 2 ** 64 - 1, float(2 ** 64), SEED_MAX + 1, -1, 1.5, True, None, float("nan"), float("inf"),
               [1, 2], {"a": 1}]
        if is_text(seed):
            bad += ["1e300", str(2 ** 64), str(SEED_MAX + 1), "-1", "1.5", "x", "9" * 5000]
        else:
            bad += ["7"]
        settled_seed = dash.session.settings.seed
        for value in bad:
            if isinstance(value, str) and is_text(seed) and len(value) <= guard_mod.TEXT_MAX:
                # text the dashboard parses itself: kept as typed, with a message, the seed unchanged
                mark = dash.message_count
                client.set(seed, value)
                wait_for(lambda: any("seed must be an integer" in t for _, t in dash.messages_since(mark)),
                         what=f"the dashboard to refuse seed {value[:20]!r}")
            else:
                refused_and_kept(dash, client, seed, value)
        settle(dash)
        assert dash.session.settings.seed == settled_seed
        assert "eed must be " in dash.gui_message.content  # "Seed must be ..." (guard) or "seed must be ..." (app)
        client.set(seed, seed_value(dash, SEED_MAX))  # the top of the range is accepted
        wait_for(lambda: seed.value == seed_value(dash, SEED_MAX), what="seed 2**32-1")
        client.set(seed, seed_value(dash, 7))
        wait_for(lambda: seed.value == seed_value(dash, 7), what="seed 7")
        wait_for(lambda: seed_value(dash, 7) in other.values_for(seed), what="the other tab to see seed 7")
        settle(dash)
        assert dash.session.settings.seed == 7
        assert not client.closed.is_set() and not other.closed.is_set()
        late = Client(dash.server.get_port())  # a new tab connects and gets the state
        try:
            late.wait_text("settings: ", timeout=30)
            assert not late.closed.is_set()
        finally:
            late.close()
    finally:
        other.close()
        client.set(seed, seed_value(dash, 0))
        wait_for(lambda: seed.value == seed_value(dash, 0))
        settle(dash)


def test_dropdowns_take_only_their_options_and_do_not_jam(dash, client):
    text = rejected_with_snap_back(dash, client, dash.gui_scenario, "../../etc/passwd")
    assert text.startswith("Scenario must be one of its options, got '../../etc/passwd' (options: pendulum-2mode")
    rejected_with_snap_back(dash, client, dash.gui_system, "vdp-nope")
    rejected_with_snap_back(dash, client, dash.gui_budget, 3)
    # Landscape x is hidden on 2-D systems: it takes nothing
    assert "hidden" in rejected_with_snap_back(dash, client, dash.gui_dim_x, "x1")
    client.set(dash.gui_system, "vdp-literal")  # a valid change still works
    wait_for(lambda: dash.gui_system.value == "vdp-literal")
    settle(dash)
    assert dash.session.settings.system == "vdp-literal"
    assert "invalid control value" not in dash.gui_message.content
    client.set(dash.gui_system, "vdp")
    wait_for(lambda: dash.gui_system.value == "vdp")
    settle(dash)


@pytest.fixture
def no_refining(dash):
    """The module's dashboard without refining, for tests of what a control takes (a refinement and the
    next steps' preparation after each accepted value would only make them wait: about 9 s here)."""
    was, dash.session.refine = dash.session.refine, False
    yield dash
    dash.session.refine = was


def test_only_the_value_may_be_set(no_refining, client):
    dash = no_refining
    h = dash.gui_lambda
    callbacks = list(h._impl.update_cb)
    for updates in ({"update_cb": []}, {"value": 1.0, "disabled": True}, {"props": None}, {"visible": False},
                    {"uuid": "x"}, {"sync_cb": None}, {}):
        assert "may set only its value" in rejected_with_snap_back(dash, client, h, raw=updates)
    assert h._impl.update_cb == callbacks and h._impl.sync_cb is not None and h.visible and not h.disabled
    # a disabled control takes nothing (Stop is disabled while no training runs)
    assert dash.gui_stop.disabled
    assert "disabled" in rejected_with_snap_back(dash, client, dash.gui_stop, True)
    # the progress bar is output only
    assert "read-only" in rejected_with_snap_back(dash, client, dash.gui_progress, 50.0)
    # the lambda slider: its own range; below 0 and above its max are refused
    assert rejected_with_snap_back(dash, client, h, -5.0).startswith("lambda must be a finite number >= 0")
    rejected_with_snap_back(dash, client, h, h.max * 10)
    rejected_with_snap_back(dash, client, h, "1")
    client.set(h, h.max / 2)
    wait_for(lambda: h.value == h.max / 2, what="lambda within the slider")
    settle(dash)
    assert dash.session.settings.lam == h.value
    client.set(h, 0.7)
    wait_for(lambda: h.value == 0.7)
    # weights 0..1, Frame integer 0..max, Replay a boolean
    rejected_with_snap_back(dash, client, dash.gui_weights[0], 1.5)
    rejected_with_snap_back(dash, client, dash.gui_frame, 2.5)
    rejected_with_snap_back(dash, client, dash.gui_frame, 10 ** 6)
    rejected_with_snap_back(dash, client, dash.gui_play, 1)
    settle(dash)


# ------------------------------------------------------------------------------------ Origin, Host
def test_foreign_origin_and_host_are_refused(dash):
    port = dash.server.get_port()
    own = {"Host": f"127.0.0.1:{port}"}
    assert handshake_status(port, {**own, "Origin": f"http://127.0.0.1:{port}"}) == 101
    assert handshake_status(port, own) == 101  # no Origin: not a browser
    assert handshake_status(port, {"Host": f"localhost:{port}", "Origin": f"http://localhost:{port}"}) == 101
    assert handshake_status(port, {**own, "Origin": "http://evil.example"}) == 403
    assert handshake_status(port, {**own, "Origin": f"http://localhost:{port}"}) == 403  # not the page's host
    assert handshake_status(port, {**own, "Origin": "null"}) == 403
    assert handshake_status(port, {**own, "Origin": f"http://127.0.0.1:{port + 1}"}) == 403
    # DNS rebinding: the page's origin equals its Host, but that Host is not ours
    rebound = {"Host": f"evil.example:{port}", "Origin": f"http://evil.example:{port}"}
    assert handshake_status(port, rebound) == 403
    assert handshake_status(port, {"Host": f"evil.example:{port}"}, upgrade=False) == 403  # the page itself
    assert handshake_status(port, own, upgrade=False) == 200
    assert handshake_status(port, {}, upgrade=False) in (400, 403)
    with pytest.raises(Exception) as exc:
        Client(port, origin="http://evil.example")
    assert "403" in str(exc.value)
    assert d_guard(dash).counts["refused"] >= 6


def test_origin_policy_rules():
    p = OriginPolicy("127.0.0.1", 8080, ["https://proxy.example"])
    ok = lambda h, o=None: p.refusal({"Host": h, **({"Origin": o} if o else {})}) is None  # noqa: E731
    assert ok("127.0.0.1:8080", "http://127.0.0.1:8080") and ok("[::1]:8080", "http://[::1]:8080")
    assert ok("LOCALHOST:8080", "http://localhost:8080")
    assert ok("proxy.example", "https://proxy.example")  # allowed origin, its own host on port 443
    assert ok("127.0.0.1:8080", "https://proxy.example")
    assert not ok("127.0.0.1:8081") and not ok("10.0.0.5:8080") and not ok("evil.example:8080")
    assert not ok("127.0.0.1:8080", "http://evil.example") and not ok("127.0.0.1:8080", "file://")
    assert not ok("127.0.0.1:8080:9") and not ok("[::1:8080") and not ok("")
    wide = OriginPolicy("0.0.0.0", 8080)
    assert wide.refusal({"Host": "10.0.0.5:8080", "Origin": "http://10.0.0.5:8080"}) is None
    assert wide.refusal({"Host": "rebind.example:8080"}) is not None
    assert normalize_origin("HTTP://Example.com:81/") == "http://example.com:81"
    for bad in ("example.com", "ftp://x", "http://x/path", "http://x:99999", "http://u:p@x"):
        with pytest.raises(ValueError, match="--allow-origin"):
            normalize_origin(bad)


def test_allow_origin_adds_an_origin(dash):
    port = dash.server.get_port()
    g = d_guard(dash)
    policy = g.policy
    try:
        guard_mod.protect(dash.server, allow_origins=["http://tool.example:9000"])
        assert handshake_status(port, {"Host": f"127.0.0.1:{port}", "Origin": "http://tool.example:9000"}) == 101
    finally:
        g.policy = policy
    assert handshake_status(port, {"Host": f"127.0.0.1:{port}", "Origin": "http://tool.example:9000"}) == 403


# ------------------------------------------------------------------------------------- bind hosts
def test_bind_host_is_resolved_before_serving(capsys):
    assert check_bind_host("127.0.0.1").remote is False
    assert check_bind_host("localhost").remote is False
    for host, match in (("999.1.1.1", "does not resolve"), ("bogus.invalid", "does not resolve"),
                        ("0.0.0.0", "--allow-remote"), ("", "--allow-remote"), ("a b", "host name or IP"),
                        ("192.0.2.1", "not an address of this machine")):
        with pytest.raises(ValueError, match=match):
            check_bind_host(host)
    assert check_bind_host("0.0.0.0", allow_remote=True).remote
    assert display_url("::1", 8080) == "http://[::1]:8080/"
    assert display_url("", 8080) == "http://127.0.0.1:8080/"
    assert display_url("0.0.0.0", 81) == "http://127.0.0.1:81/"
    assert display_url("localhost", 1) == "http://localhost:1/"
    from calm_viz.cli import main
    t0 = time.monotonic()
    for host in ("999.1.1.1", "bogus.invalid", "0.0.0.0", ""):
        assert main(["serve", "--host", host, "--port", "0"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("calm-viz serve: error: --host") and "\n" not in err
    assert main(["serve", "--allow-origin", "evil", "--port", "0"]) == 2
    assert "--allow-origin must look like" in capsys.readouterr().err
    assert time.monotonic() - t0 < 20  # no hang


class StubDashboard:
    """Stands in for the Dashboard where only serve()'s own work is tested."""

    def __init__(self, server, scenario, **kw):
        self.server = server

    def close(self):
        pass


@pytest.mark.parametrize("host", ["::1", "[::1]"])
def test_serve_prints_a_bracketed_ipv6_url(capsys, monkeypatch, host):
    """``[::1]`` as a URL writes it works as ``::1`` does (issue 21: it hung with no output, viser
    trying 1000 ports on an address it cannot bind; mutant: ``check_bind_host`` returning the host
    as given)."""
    if not socket.has_ipv6:
        pytest.skip("no IPv6")
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
    except OSError:
        pytest.skip("::1 is not available here")
    import calm_viz.app.server as server_mod
    monkeypatch.setattr(server_mod, "Dashboard", StubDashboard)
    served = {}
    thread = threading.Thread(target=lambda: served.update(out=server_mod.serve(host, 0, "vdp-2mode", block=False)),
                              daemon=True)
    thread.start()
    thread.join(60)
    assert not thread.is_alive(), f"serve({host!r}) did not return within 60 s"
    server, d = served["out"]
    try:
        port = server.get_port()
        printed = capsys.readouterr().out
        assert f"http://[::1]:{port}/" in printed and "http://::1:" not in printed  # (viser's own banner has it)
        assert guard_mod.guard_for_port(port) is not None  # guarded before any dashboard exists
        with socket.create_connection(("::1", port), timeout=5) as s:
            s.sendall(f"GET / HTTP/1.1\r\nHost: [::1]:{port}\r\n\r\n".encode())
            assert s.recv(100).startswith(b"HTTP/1.1 200")
        with socket.create_connection(("::1", port), timeout=5) as s:
            s.sendall(f"GET / HTTP/1.1\r\nHost: evil.example:{port}\r\n\r\n".encode())
            assert s.recv(100).startswith(b"HTTP/1.1 403")
    finally:
        d.close()
        server.stop()


# ------------------------------------------------------------------------------ malformed floods
def malformed_messages(dash, n: int, seed: int = 0) -> list:
    import random
    rng = random.Random(seed)
    uuids = [h._impl.uuid for h in (dash.gui_seed, dash.gui_lambda, dash.gui_scenario, dash.gui_weights[0],
                                    dash.gui_stop, dash.gui_play, dash.gui_frame)]  # (not Train: it would train)
    junk_values = [1e300, -1e300, float("nan"), float("inf"), 2 ** 64 - 1, -2 ** 63, "x" * 10000, None, True, [],
                   {"k": [1, 2]}, b"\x00\xff", [[[[[[1]]]]]], "../../etc/passwd", -0.0, 3.5]
    out = []
    for i in range(n):
        kind = i % 14
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64))))
        elif kind == 1:
            out.append(msgspec.msgpack.encode(rng.choice([1, "s", [1, 2], None, 2.5])))
        elif kind == 2:
            out.append(msgspec.msgpack.encode({"uuid": rng.choice(uuids), "updates": {"value": 1}}))  # no type
        elif kind == 3:
            out.append(msgspec.msgpack.encode({"type": rng.choice(["Nope", "GuiRemoveMessage", "", "Message"]),
                                               "uuid": "x"}))
        elif kind == 4:
            out.append(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": rng.choice(uuids)}))  # no updates
        elif kind == 5:
            out.append(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": rng.choice(uuids),
                                               "updates": {"value": 1}, "extra": 1}))
        elif kind == 6:
            out.append(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": rng.choice([1, None, [], "no"]),
                                               "updates": {"value": 1}}))
        elif kind == 7:
            out.append(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": rng.choice(uuids),
                                               "updates": rng.choice([[], "value", None, 5, {"value": 1, "x": 2}])}))
        elif kind in (8, 9, 10):
            out.append(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": rng.choice(uuids),
                                               "updates": {"value": rng.choice(junk_values)}}))
        elif kind == 11:
            out.append("a text frame " + str(i))
        elif kind == 12:
            out.append(msgspec.msgpack.encode({"type": rng.choice(sorted(guard_mod.BLOCKED_MESSAGES))}))
        else:
            out.append(msgspec.msgpack.encode({**CAMERA, "fov": rng.choice(["x", None, [1]]),
                                               "image_height": rng.choice([-1, 1e300, "h"])})[: rng.randint(1, 400)])
    return out


def test_a_thousand_malformed_messages(dash, client):
    g = d_guard(dash)
    seed_before = dash.gui_seed.value
    total_before = sum(g.counts.values())
    msgs = malformed_messages(dash, 1000)
    for m in msgs:
        client.send(m)
    client.set(dash.gui_seed, seed_value(dash, 11))  # after the flood, on the same connection: applied
    wait_for(lambda: dash.gui_seed.value == seed_value(dash, 11), timeout=20, what="the valid update after the flood")
    assert not client.closed.is_set()
    assert sum(g.counts.values()) - total_before >= 900
    assert g.counts["malformed"] > 0 and g.counts["blocked"] > 0 and g.counts["rejected"] > 0
    assert len(g.rejections) <= REJECTION_LOG
    assert getattr(dash.server, "_share_tunnel", None) is None  # ShareUrlRequest did not open a tunnel
    settle(dash)
    assert dash.session.settings.seed == 11 and dash.gui_scenario.value == "vdp-2mode"
    fresh = Client(dash.server.get_port())
    try:
        fresh.set(dash.gui_seed, seed_before)
        wait_for(lambda: dash.gui_seed.value == seed_before, what="a fresh client's update")
    finally:
        fresh.close()
    settle(dash)


def test_oversized_invalid_values_do_not_grow_memory(dash, client):
    """200 rejections of a 500 KB value (100 MB sent): what is kept is bounded (issue: +45 MB per 500)."""
    g = d_guard(dash)
    big = "w" * 500_000
    start = g.counts["rejected"]
    for _ in range(20):  # warm up the path
        client.set(dash.gui_scenario, big)
    wait_for(lambda: g.counts["rejected"] >= start + 20, timeout=20, what="warm-up rejections")
    handled = lambda: g.counts["rejected"] + g.counts["coalesced"]  # noqa: E731 - beyond 60/s, one waits per control
    rss0, before = resident_mb(), handled()
    messages = dash.message_count
    for _ in range(200):
        client.set(dash.gui_scenario, big)
    wait_for(lambda: handled() >= before + 200, timeout=30, what="200 rejections")
    grown = resident_mb() - rss0
    assert grown < 20, f"RSS grew by {grown:.1f} MB"
    assert len(g.rejections) <= REJECTION_LOG and all(len(t) <= guard_mod.MESSAGE_CHARS for _, t in g.rejections)
    assert dash.message_count - messages <= 20  # shown at most every MESSAGE_INTERVAL_S
    assert dash.gui_scenario.value == "vdp-2mode" and not client.closed.is_set()


# ------------------------------------------------------------------------------------ five tabs
SKIP_PRESS = ("Train", "Auto-train", "Save run", "Use run", "Stop")
"""Controls the every-control check leaves alone: they would start (or need) a training run."""


def valid_change(handle):
    """A value different from the current one that the control must take, or None to skip it."""
    g = viser._gui_handles
    props = handle._impl.props
    label = str(getattr(props, "label", ""))
    if any(label.startswith(x) for x in SKIP_PRESS) or not getattr(props, "visible", True) \
            or getattr(props, "disabled", False) or isinstance(handle, g.GuiProgressBarHandle):
        return None
    if isinstance(handle, g.GuiButtonHandle):
        return True
    if isinstance(handle, g.GuiCheckboxHandle):
        return not handle.value
    if isinstance(handle, g.GuiDropdownHandle):
        if label == "Scenario" and handle.value != "vdp-2mode-flipped":
            return "vdp-2mode-flipped"  # a cheap one to evaluate
        others = [o for o in props.options if o != handle.value]
        return others[-1] if others else None
    if isinstance(handle, g.GuiSliderHandle):
        lo, hi = props.min, props.max
        v = lo + (hi - lo) * 0.37
        v = int(round(v)) if isinstance(handle.value, int) else round(v / props.step) * props.step
        return v if v != handle.value else None
    if isinstance(handle, g.GuiTextHandle):
        if label.lower().startswith("seed"):
            return "12"
        if label.lower().startswith("lambda"):
            return "2.5"
    return None


def _storm(dash, clients, rng, big) -> None:
    """200 changes from the five tabs at a quick user's pace, valid and hostile mixed; then the
    dashboard holds the last valid inputs, every tab shows them, no tab was dropped and the rejection
    messages were rate-limited."""
    g = d_guard(dash)
    messages = dash.message_count
    last = {}
    t0 = time.monotonic()
    for i in range(200):
        c = clients[i % 5]
        r = rng.random()
        if r < 0.3:
            v = round(rng.uniform(0.0, dash.gui_lambda.max), 3)
            c.set(dash.gui_lambda, v)
            last["lambda"] = v
        elif r < 0.5:
            v = rng.randrange(0, 1000)
            c.set(dash.gui_seed, seed_value(dash, v))
            last["seed"] = v
        elif r < 0.6:
            v = rng.choice(["vdp", "vdp-literal"])
            c.set(dash.gui_system, v)
            last["system"] = v
        elif r < 0.7:
            c.set(dash.gui_scenario, big)
        elif r < 0.8:
            c.set(dash.gui_seed, rng.choice([1e300, -3, 2 ** 64 - 1, [1]]))
        else:
            c.set(dash.gui_lambda, rng.choice([float("nan"), -1.0, big]))
        time.sleep(0.02)  # a quick user's pace
    assert time.monotonic() - t0 < 60  # no send blocked: the server kept reading
    wait_for(lambda: dash.gui_lambda.value == last["lambda"] and dash.gui_seed.value == seed_value(dash, last["seed"])
             and dash.gui_system.value == last["system"], timeout=20, what="the last valid inputs")
    settle(dash)
    s = dash.session.settings
    assert (s.lam, s.seed, s.system, s.scenario_name) == (last["lambda"], last["seed"], last["system"], "vdp-2mode")
    for c in clients:  # every tab shows the final state
        wait_for(lambda: c.values_for(dash.gui_lambda)[-1:] == [last["lambda"]], what="a tab's final lambda")
    assert all(not c.closed.is_set() for c in clients)
    assert len(g.rejections) <= REJECTION_LOG
    assert dash.message_count - messages < 100  # rejection messages are rate-limited


def _storm_round(dash, clients, rng, big) -> tuple[float, float]:
    """:func:`_storm` from ``clients``, which are closed after it: how much the resident memory and
    the caches grew (MB), each measured after trimming the heap."""
    rss0, cached0 = resident_mb(), cached_mb(dash)
    try:
        _storm(dash, clients, rng, big)
    finally:
        for c in clients:
            c.close()
    trimmed(dash)
    return resident_mb() - rss0, cached_mb(dash) - cached0


@pytest.mark.long  # about 30 s: five tabs and 200 changes; CI runs it after the default suite
def test_five_tabs_two_hundred_changes_then_everything_works(dash):
    import random
    rng = random.Random(1)
    port = dash.server.get_port()
    clients = [Client(port) for _ in range(5)]
    wait_for(lambda: len(dash.server.get_clients()) >= 5, what="five tabs")
    for system in ("vdp-literal", "vdp"):  # warm up: the first evaluation of each system fills caches
        clients[0].set(dash.gui_system, system)
        wait_for(lambda: dash.gui_system.value == system)
        clients[0].set(dash.gui_lambda, 1.0)  # and a lambda the conditioned pair is bound at
        wait_for(lambda: dash.gui_lambda.value == 1.0)
        settle(dash)
    trimmed(dash)
    big = "z" * 200_000  # an oversized invalid value, sent again and again
    # what the caches took is bounded by their budgets (168 MB in all); the rest must stay small
    grown, cached = _storm_round(dash, clients, rng, big)
    print(f"RSS grew by {grown:.1f} MB, the caches by {cached:.1f} MB")
    if grown - max(cached, 0.0) >= 40:
        # a leak, or the allocator's high-water mark? Alone on this VM the same round grew 1.8-20.9 MB in
        # six runs and 55.5 MB in another, and 44.8 MB once in CI: a leak grows again in a second round,
        # a high-water mark is reused
        clients = [Client(port) for _ in range(5)]
        wait_for(lambda: len(dash.server.get_clients()) >= 5, what="five tabs again")
        grown, cached = _storm_round(dash, clients, rng, big)
        print(f"a second round: RSS grew by {grown:.1f} MB, the caches by {cached:.1f} MB")
    del big
    assert values_kept(150_000, 250_000) == 0  # no oversized value (nor its raw frame) is kept anywhere
    assert grown - max(cached, 0.0) < 40, f"RSS grew by {grown:.1f} MB, {cached:.1f} MB of it into the caches"

    # a new tab: every control it may use reaches the dashboard (its callbacks run)
    fresh = Client(port)
    calls = collections.Counter()
    handles = sorted(dash.server.gui._gui_input_handle_from_uuid.values(),
                     key=lambda h: h is dash.gui_scenario)  # the scenario last: it resets the others
    probes = {}
    for h in handles:
        probes[h._impl.uuid] = lambda event, uuid=h._impl.uuid: calls.update([uuid])
        h._impl.update_cb.append(probes[h._impl.uuid])  # what on_update / on_click do
    try:
        wait_for(lambda: len(dash.server.get_clients()) >= 1, what="the new tab")
        fresh.wait_text("settings: ", timeout=30)  # it has the page's state
        tried = []
        for h in handles:
            value = valid_change(h)
            if value is None:
                continue
            label = h._impl.props.label
            tried.append(label)
            n = calls[h._impl.uuid]
            fresh.set(h, value)
            wait_for(lambda: calls[h._impl.uuid] > n, what=f"{label} = {value!r} to reach the dashboard")
            if not isinstance(h, viser._gui_handles.GuiButtonHandle):
                assert h.value == value or isinstance(value, str), (label, h.value, value)
            time.sleep(0.12)  # as a browser throttles
        assert {"Scenario", "System", "lambda", "weight 1", "Seed", "Replay", "Frame", "Load pretrained"} <= set(tried), tried
        assert "invalid control value" not in dash.gui_message.content
        assert not fresh.closed.is_set()
    finally:
        fresh.close()
        for h in handles:
            h._impl.update_cb.remove(probes[h._impl.uuid])


# ------------------------------------------------------------------------------------ a real browser
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.mark.browser
@pytest.mark.slow  # about 30 s here (the page load); tests/test_browser.py drives the guarded page too
def test_a_real_browser_passes_the_guard(dash):
    """The page the dashboard serves connects (its Origin and Host are accepted) and its controls'
    messages pass validation: a button, a slider key press and a dropdown reach the dashboard."""
    try:
        from playwright import sync_api
    except ImportError:
        sync_api = None
    missing = "/usr/bin/chromium" if not os.path.exists(CHROMIUM) else "playwright" if sync_api is None else None
    if missing:
        if os.environ.get("CALM_VIZ_REQUIRE_BROWSER"):
            pytest.fail(f"CALM_VIZ_REQUIRE_BROWSER is set but {missing} is missing")
        pytest.skip(f"no {missing} (apt-get install chromium; pip install -e '.[test]')")
    port = dash.server.get_port()
    g = d_guard(dash)
    rejected = g.counts["rejected"] + g.counts["refused"] + g.counts["malformed"]
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=30000)
            w0 = round(dash.gui_weights[0].value, 6)
            page.get_by_role("button", name="Flip weights", exact=True).click()
            wait_for(lambda: round(dash.gui_weights[0].value, 6) == round(1 - w0, 6), what="Flip from the browser")
            settle(dash)
            lam = dash.gui_lambda.value
            slider = page.locator(f'[id="{dash.gui_lambda._impl.uuid}"]').get_by_role("slider")
            slider.focus()
            slider.press("ArrowRight")
            wait_for(lambda: dash.gui_lambda.value > lam, what="a lambda step from the browser")
            settle(dash)
            page.locator(f'[id="{dash.gui_system._impl.uuid}"]').click()
            page.get_by_role("option", name="vdp-literal", exact=True).click()
            wait_for(lambda: dash.gui_system.value == "vdp-literal", what="a dropdown choice from the browser")
        finally:
            browser.close()
    assert g.counts["rejected"] + g.counts["refused"] + g.counts["malformed"] == rejected
    dash.gui_system.value = "vdp"
    settle(dash)
