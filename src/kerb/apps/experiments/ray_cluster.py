"""Joining a Ray cluster for ``--ray ADDRESS``: ``local`` (a new one-machine cluster),
``auto`` (the one ``ray start`` left on this machine) or ``HOST:PORT`` (a head started with
``ray start --head --port=PORT``), with Ray's token authentication as the cluster has it.

Ray 2.60's ``ray start`` turns token authentication on when it finds a token, but a client given
an explicit address keeps it off unless ``RAY_AUTH_MODE=token`` is set, and then retries for
20 s and raises a bare ``ConnectionError``. Here a client that has a token
(``RAY_AUTH_TOKEN``, ``RAY_AUTH_TOKEN_PATH`` or Ray's default token file) and no
``RAY_AUTH_MODE`` of its own authenticates with it, an address where nothing listens fails
within ``PROBE_TIMEOUT_S``, and a refused connection ends in one line that says what to set.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from kerb.apps.experiments.jobs import ExperimentError

AUTH_MODE_ENV = "RAY_AUTH_MODE"
TOKEN_ENV = "RAY_AUTH_TOKEN"
TOKEN_PATH_ENV = "RAY_AUTH_TOKEN_PATH"
PROBE_TIMEOUT_S = 2.0
"""How long a TCP connect to the head's port may take before the address counts as dead [s]."""


def default_token_path() -> Path:
    """Where ``ray start`` keeps the cluster's token when none is given: ``~/.ray/auth_token``."""
    return Path.home() / ".ray" / "auth_token"


def token_source(env: Mapping[str, str] | None = None) -> str | None:
    """The first of Ray's token sources that holds a token (an env var name or a file path),
    or None; in Ray's own order of precedence."""
    env = os.environ if env is None else env
    if env.get(TOKEN_ENV, "").strip():
        return TOKEN_ENV
    if env.get(TOKEN_PATH_ENV):
        return TOKEN_PATH_ENV
    path = default_token_path()
    if path.is_file() and path.read_text(encoding="utf-8", errors="replace").strip():
        return str(path)
    return None


def parse_address(address: str) -> tuple[str, int] | None:
    """(host, port) of a ``HOST:PORT`` address; None for ``local``, ``auto`` and ``ray://``
    client addresses (Ray resolves those itself); ExperimentError naming a malformed one."""
    if address in ("local", "auto") or address.startswith("ray://"):
        return None
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ExperimentError(
            f"--ray {address!r} is not an address: give HOST:PORT of a head started with "
            "`ray start --head --port=PORT`, 'auto' (the cluster ray start left on this "
            "machine) or 'local' (a new one on this machine)"
        )
    return host.strip("[]"), int(port)


def probe(host: str, port: int, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """ExperimentError within ``timeout_s`` when nothing accepts TCP connections at host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return
    except OSError as err:
        raise ExperimentError(
            f"no Ray head answers at {host}:{port} ({err.strerror or err}): start one there with "
            f"`ray start --head --port={port}`, or check the address and the firewall"
        ) from None


def choose_auth_mode(log: Callable[[str], None]) -> str:
    """The client's ``RAY_AUTH_MODE``: the user's when set, else ``token`` when a token is at
    hand (and the variable is set so for Ray), else ``disabled``."""
    mode = os.environ.get(AUTH_MODE_ENV)
    if mode:
        return mode.lower()
    source = token_source()
    if source is None:
        return "disabled"
    os.environ[AUTH_MODE_ENV] = "token"
    log(f"  Ray: token authentication with the token from {source}")
    return "token"


def refused_message(address: str, mode: str, err: BaseException) -> str:
    """One line: the cluster at ``address`` refused this client, and what to set."""
    if mode == "token":
        fix = (
            "this client sent a token: give it the head's own (`ray get-auth-token` on the head "
            f"prints it; set {TOKEN_ENV} or copy it to {default_token_path()}), or set "
            f"{AUTH_MODE_ENV}=disabled if the cluster was started without authentication"
        )
    else:
        fix = (
            f"the cluster probably asks for a token (Ray's default since 2.59): set "
            f"{AUTH_MODE_ENV}=token and {TOKEN_ENV} to the head's token (`ray get-auth-token` on "
            f"the head prints it), or copy it to {default_token_path()}"
        )
    return f"could not join the Ray cluster at {address} ({type(err).__name__}): {fix}"


@contextlib.contextmanager
def joined(address: str, log: Callable[[str], None]) -> Iterator[Any]:
    """The ``ray`` module, joined to ``address`` for the body (left as it is when Ray is
    already up), then shut down; ExperimentError with one line when the cluster cannot be
    joined. The auth mode is chosen before Ray is imported: Ray reads it once."""
    target = parse_address(address)
    if target is not None:
        probe(*target)
    mode = "" if address == "local" else choose_auth_mode(log)
    try:
        import ray
    except ImportError:
        raise ExperimentError(
            "--ray needs the ray package: pip install 'kerb[ray]' (or ray) on every node"
        ) from None
    if ray.is_initialized():
        yield ray
        return
    try:
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError) as err:
        if address == "local":
            raise ExperimentError(f"could not start a local Ray cluster: {err}") from None
        raise ExperimentError(refused_message(address, mode or "disabled", err)) from None
    try:
        yield ray
    finally:
        ray.shutdown()
