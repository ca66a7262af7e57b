"""CURVE keys for network endpoints: `dronehold keys [--dir DIR]` and the loaders.

The daemon (api server, bus) and every client (`dronehold.client`, the TUI,
remote stages) call `server_keys` / `client_keys` when an endpoint is tcp and
`[runtime] curve_keys_dir` is set. Layout of DIR:

  server.key, server.key_secret     the daemon's pair
  client.key, client.key_secret     a client's pair (copy both to the operator's machine)
  authorized/                       public keys of the clients the daemon accepts

`zmq.auth.create_certificates` writes secret files 0644; `generate` makes
them 0600 and the folder 0700.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import zmq
import zmq.auth

from dronehold.errors import ConfigError
from dronehold.transport.endpoints import is_loopback

AUTHORIZED = "authorized"


def generate(directory: str | os.PathLike, client_name: str = "client", overwrite: bool = False) -> dict[str, Path]:
    """Write a server pair (unless present) and a client pair; authorise the client."""
    if not zmq.has("curve"):
        raise ConfigError("this libzmq has no CURVE support")
    d = Path(directory).expanduser()
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    out: dict[str, Path] = {}
    for name in ("server", client_name):
        public, secret = d / f"{name}.key", d / f"{name}.key_secret"
        if public.exists() and not overwrite and name == "server":
            out[name] = public   # keep the daemon's identity: clients already trust it
            continue
        if (public.exists() or secret.exists()) and not overwrite:
            raise ConfigError(f"{public} exists (use --force to replace it)")
        zmq.auth.create_certificates(str(d), name)
        os.chmod(secret, 0o600)
        os.chmod(public, 0o644)
        out[name] = public
    auth = d / AUTHORIZED
    auth.mkdir(mode=0o700, exist_ok=True)
    shutil.copyfile(d / f"{client_name}.key", auth / f"{client_name}.key")
    return out


def _load(path: Path, secret: bool) -> tuple[bytes, bytes | None]:
    if not path.exists():
        raise ConfigError(f"CURVE key {path} missing (run `dronehold keys --dir {path.parent}`)")
    if secret and path.stat().st_mode & 0o077:
        raise ConfigError(f"CURVE secret key {path} is readable by others: chmod 600 {path}")
    try:
        public, sec = zmq.auth.load_certificate(str(path))
    except (ValueError, OSError) as exc:
        raise ConfigError(f"CURVE key {path} unreadable: {exc}") from None
    if secret and sec is None:
        raise ConfigError(f"CURVE key {path} holds no secret key")
    return public, sec


def server_keys(directory: str | os.PathLike) -> tuple[bytes, bytes, Path]:
    """(public, secret, authorized-clients folder) of the daemon."""
    d = Path(directory).expanduser()
    public, secret = _load(d / "server.key_secret", secret=True)
    auth = d / AUTHORIZED
    if not auth.is_dir() or not any(auth.glob("*.key")):
        raise ConfigError(f"no authorised client keys in {auth} (run `dronehold keys --dir {d}`)")
    return public, secret, auth  # type: ignore[return-value]


def client_keys(directory: str | os.PathLike, client_name: str = "client") -> tuple[bytes, bytes, bytes]:
    """(client public, client secret, server public) for a connecting client."""
    d = Path(directory).expanduser()
    public, secret = _load(d / f"{client_name}.key_secret", secret=True)
    server_public, _ = _load(d / "server.key", secret=False)
    return public, secret, server_public  # type: ignore[return-value]


def apply_client(sock: zmq.Socket, directory: str | os.PathLike, client_name: str = "client") -> None:
    public, secret, server_public = client_keys(directory, client_name)
    sock.curve_publickey = public
    sock.curve_secretkey = secret
    sock.curve_serverkey = server_public


_AUTHENTICATORS: dict[int, object] = {}


def secure_server(ctx: zmq.Context, sock: zmq.Socket, endpoint: str, keys_dir: str, key: str) -> bool:
    """Make `sock` a CURVE server when `endpoint` is tcp and keys are configured.
    Returns True when CURVE is on. Raises ConfigError for a network endpoint
    without keys, or missing/unsafe key files."""
    if not endpoint.startswith("tcp://"):
        return False
    if not keys_dir:
        if is_loopback(endpoint):
            return False
        raise ConfigError(f"{key} {endpoint} is a network endpoint: set [runtime] curve_keys_dir "
                          f"(generate keys with `dronehold keys --dir DIR`)")
    public, secret, authorized = server_keys(keys_dir)
    if id(ctx) not in _AUTHENTICATORS:
        from zmq.auth.thread import ThreadAuthenticator
        auth = ThreadAuthenticator(ctx)
        auth.start()
        auth.configure_curve(domain="*", location=str(authorized))
        _AUTHENTICATORS[id(ctx)] = auth
    sock.curve_server = True
    sock.curve_publickey = public
    sock.curve_secretkey = secret
    return True


def stop_authenticator(ctx: zmq.Context) -> None:
    auth = _AUTHENTICATORS.pop(id(ctx), None)
    if auth is not None:
        auth.stop()  # type: ignore[attr-defined]


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold keys", description="Generate CURVE key pairs (server + client) for tcp endpoints of the daemon.")
    ap.add_argument("--dir", default="~/.config/dronehold/keys", help="key folder (default ~/.config/dronehold/keys); set [runtime] curve_keys_dir to it")
    ap.add_argument("--client", default="client", help="name of the client key pair (default client)")
    ap.add_argument("--force", action="store_true", help="replace an existing client pair")
    args = ap.parse_args(argv)
    written = generate(args.dir, args.client, overwrite=args.force)
    d = Path(args.dir).expanduser()
    print(f"server key: {written['server']}  (secret {d / 'server.key_secret'}, 0600)")
    print(f"client key: {written[args.client]}  (secret {d / (args.client + '.key_secret')}, 0600; authorised in {d / AUTHORIZED})")
    print(f"set `curve_keys_dir = \"{d}\"` in [runtime]; give a client {args.client}.key, {args.client}.key_secret and server.key", file=sys.stderr)
    return 0
