"""Who may reach the dashboard: the bind address (:func:`check_bind_host`: loopback unless
``--allow-remote``), the URL to print (:func:`display_url`), and which ``Host`` and ``Origin`` headers
a server accepts (:class:`OriginPolicy`, applied to every handshake by :mod:`calm_viz.app.guard`).
"""

from __future__ import annotations

import ipaddress
import socket
import threading
from dataclasses import dataclass
from typing import Any, Iterable
from urllib.parse import urlsplit

LOCAL_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::"})


def short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters (never formats a huge value in full)."""
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, int):
        if value.bit_length() > 200:
            return f"an integer of {value.bit_length()} bits"
        text = str(value)
    elif isinstance(value, float):
        text = f"{value:g}"
    elif isinstance(value, (str, bytes)):
        text = repr(value[: limit + 1])
    elif isinstance(value, (list, tuple, dict)):
        text = f"a {type(value).__name__} of {len(value)} items"
    else:
        text = f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def url_host(host: str) -> str:
    """The host part of a URL for a bind address: IPv6 in brackets, a wildcard as 127.0.0.1."""
    if host in WILDCARD_HOSTS:
        return "127.0.0.1" if host != "::" else "[::1]"
    if ":" in host and not host.startswith("["):
        return f"[{host}]"
    return host


def display_url(host: str, port: int) -> str:
    """``http://HOST:PORT/`` as a browser on this machine can open it."""
    return f"http://{url_host(host)}:{port}/"


@dataclass(frozen=True)
class BindCheck:
    """What ``--host`` means: its addresses, and whether other machines could reach it."""

    host: str
    """The address to bind (an IPv6 literal without brackets)."""
    addresses: tuple[str, ...]
    remote: bool


def _resolve(host: str, timeout: float) -> list[str]:
    result: dict = {}

    def run():
        try:
            infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
            result["addresses"] = sorted({info[4][0] for info in infos})
        except (OSError, UnicodeError) as exc:
            result["error"] = exc

    thread = threading.Thread(target=run, daemon=True, name="calm-viz-resolve")
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        raise ValueError(f"--host {host!r} did not resolve within {timeout:g} s")
    if "error" in result:
        exc = result["error"]
        raise ValueError(f"--host {host!r} does not resolve to an address ({getattr(exc, 'strerror', None) or exc})")
    return result["addresses"]


def check_bind_host(host: str, *, allow_remote: bool = False, timeout: float = 3.0) -> BindCheck:
    """Resolve ``host`` before serving: a name that does not resolve, an address that is not this
    machine's (no socket binds it), or (without ``allow_remote``) an address other machines can reach
    is a ValueError with a one-line reason. Wildcards (``''``, ``0.0.0.0``, ``::``) mean every
    interface; an IPv6 address may come in brackets (``[::1]``): :attr:`BindCheck.host` is without them,
    the address to bind."""
    if not isinstance(host, str) or len(host) > 253 or any(c.isspace() for c in host) or "\x00" in host:
        raise ValueError(f"--host must be a host name or IP address, got {short(host)}")
    if host.startswith("[") and host.endswith("]"):  # an IPv6 literal as a URL writes it: [::1]
        host = host[1:-1]
    if host in WILDCARD_HOSTS:
        addresses, remote = (host or "0.0.0.0",), True
    else:
        addresses = tuple(_resolve(host, timeout))
        remote = False
        for addr in addresses:
            ip = ipaddress.ip_address(addr.split("%")[0])
            if ip.is_unspecified:
                remote = True
                continue
            family = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
            try:  # an address no socket can bind would make viser try 1000 ports and wait forever
                with socket.socket(family, socket.SOCK_STREAM) as s:
                    s.bind((addr, 0))
            except OSError as exc:
                raise ValueError(f"--host {host!r} ({addr}) is not an address of this machine "
                                 f"({exc.strerror or exc})") from None
            remote = remote or not ip.is_loopback
    if remote and not allow_remote:
        raise ValueError(f"--host {host!r} would let other machines reach the dashboard, which has no "
                         "authentication; pass --allow-remote to bind it anyway (or use 127.0.0.1)")
    return BindCheck(host, addresses, remote)


def normalize_origin(origin: str) -> str:
    """``scheme://host[:port]`` lower-cased; a ValueError for anything else."""
    if not isinstance(origin, str) or len(origin) > 300:
        raise ValueError(f"--allow-origin must look like http://host:port, got {short(origin)}")
    parts = urlsplit(origin.strip())
    try:
        parts.port
    except ValueError:
        raise ValueError(f"--allow-origin {origin!r} has an invalid port") from None
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/") \
            or parts.query or parts.fragment or parts.username or parts.password:
        raise ValueError(f"--allow-origin must look like http://host:port (scheme, host, optional port; "
                         f"no path), got {origin!r}")
    return f"{parts.scheme}://{parts.netloc.lower()}"


def _split_hostport(text: str) -> tuple[str, int | None]:
    """``host[:port]`` or ``[v6][:port]`` -> (host lower-cased, port or None); ValueError if bad."""
    text = text.strip().lower()
    if text.startswith("["):
        end = text.index("]")
        host, rest = text[1:end], text[end + 1:]
    else:
        host, _, port = text.partition(":")
        rest = ":" + port if _ else ""
    if rest and not rest.startswith(":"):
        raise ValueError(text)
    port = int(rest[1:]) if rest else None
    if port is not None and not 0 < port < 65536:
        raise ValueError(text)
    return host, port


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


class OriginPolicy:
    """Which ``Host`` and ``Origin`` headers a server on ``host:port`` accepts (see the module doc)."""

    def __init__(self, host: str, port: int, allow_origins: Iterable[str] = ()):
        self.port = int(port)
        self.allow_origins = frozenset(normalize_origin(o) for o in allow_origins)
        names = set(LOCAL_NAMES)
        bind = host.strip("[]").lower()
        wide = bind in WILDCARD_HOSTS or not (bind in LOCAL_NAMES or (_is_ip(bind) and ipaddress.ip_address(bind).is_loopback))
        if bind not in WILDCARD_HOSTS:
            names.add(bind)
        if wide:
            for name in (socket.gethostname(), socket.getfqdn()):
                names.add(name.lower())
        self.allow_any_ip = wide
        self.hosts = {(n, self.port) for n in names}
        for origin in self.allow_origins:
            parts = urlsplit(origin)
            self.hosts.add((parts.hostname, parts.port or (443 if parts.scheme == "https" else 80)))

    def host_ok(self, host_header: str | None) -> bool:
        if not host_header:
            return False
        try:
            host, port = _split_hostport(host_header)
        except ValueError:
            return False
        if port is None:  # the scheme's default port (a proxy in front may speak https)
            return (host, 80) in self.hosts or (host, 443) in self.hosts
        if (host, port) in self.hosts:
            return True
        return self.allow_any_ip and port == self.port and _is_ip(host)

    def refusal(self, headers) -> str | None:
        """Why a request with these headers is refused, or None."""
        host_header = headers.get("Host")
        if not self.host_ok(host_header):
            return f"Host {short(host_header)} is not an address of this dashboard"
        origin = headers.get("Origin")
        if origin is None:
            return None
        try:
            norm = normalize_origin(origin)
        except ValueError:
            return f"Origin {short(origin)} is not allowed"
        if norm in self.allow_origins:
            return None
        parts = urlsplit(norm)
        default = 443 if parts.scheme == "https" else 80
        try:
            host, port = _split_hostport(host_header)
        except ValueError:
            return f"Origin {short(origin)} is not allowed"
        if (parts.hostname, parts.port or default) == (host, port or default):
            return None
        return f"Origin {short(origin)} is not allowed (use --allow-origin to add it)"
