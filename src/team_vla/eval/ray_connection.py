"""Joining Ray for ``team-vla eval --ray``: importing it (an optional dependency), starting a
local cluster or joining one, and one-line errors for an address where none answers.

Ray is optional (``pip install 'team-vla[ray]'``); nothing here imports it at module import.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import sys
from typing import Any

RAY_INSTALL_HINT = "pip install 'team-vla[ray]' (or: pip install 'ray>=2.40,<3')"
#: object store of a local cluster started by ``--ray`` (results are a few kB per episode)
LOCAL_OBJECT_STORE_MB = 256


class RayUnavailable(RuntimeError):
    """Ray is not installed (or does not import); the message says how to install it."""


class RayConnectError(RuntimeError):
    """``--ray auto|ADDRESS`` found no cluster there, or one this process cannot join; the
    message is one line saying what the address means and what to do."""


#: set before ``import ray``: a local cluster then binds 127.0.0.1 only (Ray's own switch,
#: the single-machine mode it uses on macOS and Windows), instead of the machine's address
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def import_ray(loopback: bool = False) -> Any:
    """The ``ray`` module, or :class:`RayUnavailable` saying how to install it.

    ``loopback``: a local cluster started by this process will listen on 127.0.0.1 only
    (takes effect when Ray is first imported; a value already in the environment is kept).
    """
    if loopback and "ray" not in sys.modules:
        os.environ.setdefault(LOOPBACK_ENV, "0")
    try:
        import ray
    except ImportError as err:
        raise RayUnavailable(f"--ray needs Ray, which is not installed ({err}): {RAY_INSTALL_HINT}") from err
    return ray


def connect(ray: Any, address: str | None) -> bool:
    """Initialise Ray unless it is already; returns True if this call did (then shut it down).

    ``address`` None or ``"local"``: start a local cluster on this machine (no dashboard,
    a small object store, no usage statistics sent; on 127.0.0.1 only when Ray was
    imported with ``import_ray(loopback=True)``); ``"auto"``: the cluster this
    machine belongs to (``ray start``); otherwise ``HOST:PORT`` of a head node or a
    ``ray://HOST:10001`` client address.

    Raises :class:`RayConnectError` (one line: what the address means, what to do) when no
    cluster is there or it runs another Ray or Python version; a head node's address is
    probed first, since Ray itself waits minutes for one that does not answer.
    """
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network calls of our own making
    common: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address in (None, "local"):
        ray.init(include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_MB * 1024**2, **common)
        return True
    if address != "auto":
        probe_head(address)
    elif os.environ.get("RAY_ADDRESS", "") not in ("", "auto", "local"):  # what 'auto' then joins
        probe_head(os.environ["RAY_ADDRESS"], flag="--ray auto ($RAY_ADDRESS)")
    try:
        ray.init(address=address, **common)
    except ConnectionError as err:
        raise RayConnectError(_connection_message(address, err)) from err
    except RuntimeError as err:
        if "version" not in str(err).lower():
            raise
        raise RayConnectError(version_mismatch_message(address, str(err))) from err
    return True


#: what to do when ``--ray auto`` or ``--ray ADDRESS`` finds no cluster
_START_HINT = (
    "start one with `ray start --head` (then --ray auto on that machine, or --ray HEAD:6379 from another), "
    "or use plain --ray for a local cluster of this run"
)


def split_address(address: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[V6]:PORT`` or ``ray://HOST:PORT`` -> (host, port); ValueError otherwise."""
    m = re.fullmatch(r"(?:ray://)?(\[[0-9A-Fa-f:.]+\]|[^:/\[\]\s]+):(\d{1,5})", address.strip())
    if not m or not 1 <= int(m.group(2)) <= 65535:
        raise ValueError(
            f"--ray {address!r}: expected nothing (a local cluster), 'auto' or a head node's HOST:PORT "
            "(e.g. 10.0.0.5:6379; ray://HOST:10001 for Ray Client)"
        )
    return m.group(1).strip("[]"), int(m.group(2))


def probe_head(address: str, timeout_s: float = 5.0, flag: str = "--ray") -> None:
    """RayConnectError unless something accepts a TCP connection at ``address`` within ``timeout_s``."""
    try:
        host, port = split_address(address)
    except ValueError as err:
        raise RayConnectError(str(err).replace("--ray", flag, 1)) from None
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except socket.gaierror as err:
        raise RayConnectError(f"{flag} {address}: host {host!r} is not known ({err.strerror}); {_START_HINT}") from err
    except OSError as err:
        why = err.strerror or (f"no answer in {timeout_s:g} s" if isinstance(err, TimeoutError) else type(err).__name__)
        raise RayConnectError(f"{flag} {address}: no Ray head node answers at {host}:{port} ({why}); {_START_HINT}") from err


def _connection_message(address: str, err: BaseException) -> str:
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    if address == "auto" and "Could not find any running Ray instance" in first:
        return (
            "--ray auto: no Ray cluster runs on this machine ('auto' joins the cluster that `ray start` started "
            f"here, or the one $RAY_ADDRESS names); {_START_HINT}"
        )
    return f"--ray {address}: cannot join the Ray cluster there: {first}"


def version_mismatch_message(address: str, text: str) -> str:
    """Ray's several-line "Version mismatch" error as one line saying what to install."""
    m = re.search(
        r"cluster was started with:\s*Ray: (\S+)\s*Python: (\S+).*?was started with:\s*Ray: (\S+)\s*Python: (\S+)",
        text, re.S,
    )
    if m is None:
        return f"--ray {address}: " + " ".join(text.split())
    ray_c, py_c, ray_here, py_here = m.groups()
    return (
        f"--ray {address}: the cluster runs Ray {ray_c} on Python {py_c}, this process Ray {ray_here} on Python "
        f"{py_here}; both sides need the same: pip install 'ray=={ray_c}' here (in Python {py_c}), or start the "
        "cluster from this environment"
    )
