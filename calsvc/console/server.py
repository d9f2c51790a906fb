"""Running the console: its zenoh sessions, the web application, uvicorn on a bound socket."""

from __future__ import annotations

import json
import logging
import socket
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calsvc.console.app import Console, build_app
from calsvc.console.hub import Hub
from calsvc.console.results import Reports

log = logging.getLogger("calsvc.console")
DEFAULT_LISTEN = "127.0.0.1:8080"


class ConsoleSetupError(ValueError):
    """Bad input to the console: one line, exit status 2."""


@dataclass
class ZenohOptions:
    connect: str | None = None
    config: Path | None = None  # the daemon's calsvc.toml: its zenoh section, as the CLI clients use it
    zenoh_config: Path | None = None  # a zenoh JSON5 client configuration, for every role
    roles: dict[str, Path] = field(default_factory=dict)  # "operator"/"viewer" -> JSON5 with that role's user


def _native(path: Path, connect: str | None) -> Any:
    import zenoh

    try:
        native = zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh reports a bad file as a plain exception
        last = [line.strip(" =") for line in str(exc).splitlines() if line.strip(" =|^")][-1:] or [""]
        raise ConsoleSetupError(f"{path}: not a usable zenoh configuration: {last[0]}") from None
    if connect:
        native.insert_json5("connect/endpoints", json.dumps([connect]))
    return native


def zenoh_configs(options: ZenohOptions) -> dict[str, Any]:
    """role -> zenoh.Config: "default" (from --connect/--config/--zenoh-config) unless both roles have their own."""
    from calsvc.config import DEFAULT_ENDPOINT, ConfigError, ZenohConfig, load_config

    configs: dict[str, Any] = {role: _native(path, options.connect) for role, path in options.roles.items()}
    if set(configs) >= {"operator", "viewer"}:
        return configs
    if options.zenoh_config is not None:
        configs["default"] = _native(options.zenoh_config, options.connect)
        return configs
    if options.config is not None:
        try:
            zconf = load_config(options.config).service.zenoh.client()
        except ConfigError as exc:
            raise ConsoleSetupError(str(exc)) from None
        if options.connect:
            zconf = zconf.model_copy(update={"connect": [options.connect]})
    else:
        zconf = ZenohConfig(listen=[], connect=[options.connect or DEFAULT_ENDPOINT])
    configs["default"] = zconf.to_zenoh()
    return configs


def parse_listen(listen: str) -> tuple[str, int]:
    host, sep, port = listen.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConsoleSetupError(f"--listen {listen!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}")
    return host, int(port)


def bind(listen: str) -> socket.socket:
    host, port = parse_listen(listen)
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot listen on {listen}: {exc.strerror or exc}") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def make_console(users: Path, options: ZenohOptions, cache: Path | None = None, secure: bool = False,
                 timeout: float = 10.0) -> Console:
    """Users checked first (a bad file is a setup error), then the zenoh sessions are opened."""
    from calsvc.console.mesh import Mesh
    from calsvc.console.users import UsersFileError, load_users

    try:
        load_users(users)
    except UsersFileError as exc:
        raise ConsoleSetupError(str(exc)) from None
    configs = zenoh_configs(options)
    hub = Hub()
    try:
        mesh = Mesh(configs, hub, timeout=timeout)
    except Exception as exc:  # zenoh.ZError: no router in client mode, TLS refused, credentials refused
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RuntimeError(f"cannot open the zenoh session: {first}") from None
    cache_dir = cache if cache is not None else Path(tempfile.mkdtemp(prefix="calsvc-console-"))
    return Console(users_file=users, mesh=mesh, hub=hub, reports=Reports(cache_dir), secure=secure)


class Server:
    """uvicorn serving the console's app on a bound socket; ``run()`` blocks, ``start()`` uses a thread."""

    def __init__(self, console: Console, sock: socket.socket, cert: Path | None = None, key: Path | None = None,
                 log_level: str = "warning") -> None:
        import uvicorn

        app = build_app(console)
        inner = app.router.lifespan_context

        from contextlib import asynccontextmanager

        @asynccontextmanager
        async def lifespan(a: Any) -> Any:
            async with inner(a):
                console.mesh.start_live()
                yield

        app.router.lifespan_context = lifespan
        self.console, self.sock = console, sock
        self.config = uvicorn.Config(app, log_level=log_level, access_log=False, timeout_graceful_shutdown=3,
                                     ssl_certfile=str(cert) if cert else None, ssl_keyfile=str(key) if key else None,
                                     lifespan="on", proxy_headers=False)
        self.server = uvicorn.Server(self.config)
        self.thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.sock.getsockname()[:2]
        scheme = "https" if self.config.ssl_certfile else "http"
        return f"{scheme}://{'[' + host + ']' if ':' in host else host}:{port}"

    def run(self) -> None:
        try:
            self.server.run(sockets=[self.sock])
        finally:
            self.console.mesh.close()

    def start(self) -> Server:
        self.thread = threading.Thread(target=self.run, name="calsvc-console", daemon=True)
        self.thread.start()
        import time

        deadline = time.monotonic() + 20.0
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the console did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(timeout=10.0)
