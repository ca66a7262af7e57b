"""Where the daemon's sockets live: the runtime directory and every ZeroMQ endpoint.

Called by the daemon (to bind), by every stage process and by clients
(`dronehold.client`, the TUI) to connect. Local endpoints are ipc sockets in the
runtime directory (`[runtime] runtime_dir`, else `$RUNTIME_DIRECTORY` as set by
systemd, else `/tmp/dronehold-$UID`), so only the owning user can reach them.
A configured `tcp://ADDR:PORT` endpoint replaces the ipc one:

- `bus_endpoint = "tcp://ADDR:P"`: stages publish into port P (the daemon's
  XSUB) and subscribe on port P+1 (its XPUB), so a remote stage needs one
  address; the link's emergency socket is on P+2.
- `api_endpoint`, `telemetry_endpoint`: the operator ROUTER and PUB.

`check_endpoint` turns a malformed endpoint into a ConfigError naming the key.
"""

from __future__ import annotations

import ipaddress
import os
import re
from pathlib import Path

import zmq

from dronehold.config import Settings
from dronehold.errors import ConfigError, DroneholdError

_TCP = re.compile(r"^tcp://(?P<host>\[[0-9a-fA-F:]+\]|[^:/\s]+):(?P<port>\d{1,5})$")


def runtime_dir(settings: Settings) -> Path:
    """The folder of the ipc sockets (created 0700 when it does not exist)."""
    configured = settings.runtime.runtime_dir or os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    path = Path(configured).expanduser() if configured else Path(f"/tmp/dronehold-{os.getuid()}")
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"runtime.runtime_dir: cannot create {path}: {exc.strerror}") from None
    return path


def check_endpoint(endpoint: str, key: str) -> str:
    """Validate an `ipc://PATH` or `tcp://ADDR:PORT` endpoint; return it unchanged."""
    if endpoint.startswith("ipc://"):
        if len(endpoint) <= len("ipc://"):
            raise ConfigError(f"{key}: ipc endpoint has no path")
        if len(endpoint.encode()) - len("ipc://") > 107:   # sun_path limit of AF_UNIX
            raise ConfigError(f"{key}: ipc path too long for a unix socket: {endpoint}")
        return endpoint
    m = _TCP.match(endpoint)
    if not m:
        raise ConfigError(f"{key}: {endpoint!r} is not ipc://PATH or tcp://ADDRESS:PORT")
    port = int(m.group("port"))
    if not 0 < port < 65536:
        raise ConfigError(f"{key}: port {port} out of range 1..65535")
    return endpoint


def tcp_host_port(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a tcp endpoint, None for ipc."""
    m = _TCP.match(endpoint)
    return (m.group("host").strip("[]"), int(m.group("port"))) if m else None


def is_loopback(endpoint: str) -> bool:
    """True for ipc and for tcp on a loopback address (no CURVE needed)."""
    hp = tcp_host_port(endpoint)
    if hp is None:
        return endpoint.startswith("ipc://")
    host = hp[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False    # a host name or interface name: treat as network


def check_local_endpoint(endpoint: str, key: str, why: str) -> str:
    """`check_endpoint`, and ipc or loopback tcp only (ConfigError saying `why` otherwise)."""
    check_endpoint(endpoint, key)
    if not is_loopback(endpoint):
        raise ConfigError(f"{key} {endpoint}: {why} (ipc:// or tcp://127.0.0.1:PORT)")
    return endpoint


def _shift_port(endpoint: str, by: int, key: str) -> str:
    host, port = tcp_host_port(endpoint)  # type: ignore[misc]
    if port + by > 65535:
        raise ConfigError(f"{key}: port {port} leaves no room for port {port + by}")
    h = f"[{host}]" if ":" in host else host
    return f"tcp://{h}:{port + by}"


def endpoints(settings: Settings) -> dict[str, str]:
    """Every endpoint of the daemon: api (ROUTER), telemetry (PUB), bus_sub (the
    XSUB stages publish into), bus_pub (the XPUB stages subscribe to), emergency
    (the link process's direct socket)."""
    rt = settings.runtime
    need_dir = not (rt.bus_endpoint and rt.api_endpoint and rt.telemetry_endpoint)
    d = runtime_dir(settings) if need_dir else None
    out: dict[str, str] = {}
    if rt.bus_endpoint:
        check_endpoint(rt.bus_endpoint, "runtime.bus_endpoint")
        if rt.bus_endpoint.startswith("tcp://"):
            out["bus_sub"] = rt.bus_endpoint
            out["bus_pub"] = _shift_port(rt.bus_endpoint, 1, "runtime.bus_endpoint")
            out["emergency"] = _shift_port(rt.bus_endpoint, 2, "runtime.bus_endpoint")
        else:
            base = rt.bus_endpoint
            out["bus_sub"], out["bus_pub"], out["emergency"] = base + ".in", base + ".out", base + ".emergency"
    else:
        out["bus_sub"] = f"ipc://{d}/bus-in.sock"
        out["bus_pub"] = f"ipc://{d}/bus-out.sock"
        out["emergency"] = f"ipc://{d}/emergency.sock"
    out["api"] = check_endpoint(rt.api_endpoint, "runtime.api_endpoint") if rt.api_endpoint else f"ipc://{d}/api.sock"
    out["telemetry"] = (check_endpoint(rt.telemetry_endpoint, "runtime.telemetry_endpoint")
                        if rt.telemetry_endpoint else f"ipc://{d}/telemetry.sock")
    for key, ep in out.items():
        check_endpoint(ep, f"runtime endpoint {key}")
    return out


def bind(sock: zmq.Socket, endpoint: str, key: str) -> None:
    """bind with a clear error for an address in use or a bad address."""
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        if exc.errno == zmq.EADDRINUSE:
            raise DroneholdError(f"{key} {endpoint}: address already in use (is another daemon running?)") from None
        raise DroneholdError(f"{key} {endpoint}: cannot bind: {exc}") from None
