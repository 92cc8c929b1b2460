"""Where a launcher's Ray cluster is and whether it answers: the address forms of
``--address`` (``HOST:PORT``, ``ray://HOST:PORT``, ``auto``) and a TCP probe of its port. Ray-free,
used by the launcher (``workers.job``), the paper job and the supervisor.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

from glucorl.jobs import JobError


def cluster_endpoint(address: str | None) -> tuple[str, int] | None:
    """The (host, port) a launcher reaches its cluster at: the GCS of ``HOST:PORT``, the Ray
    Client server of ``ray://HOST:PORT``, the cluster ``auto`` finds (``RAY_ADDRESS``, else
    the one ``ray start`` started on this machine); None for the embedded Ray and an ``auto``
    that finds none (Ray then says why). Raises
    :class:`JobError` on an address of neither form."""
    if address is None:
        return None
    if address == "auto":  # as Ray finds it: RAY_ADDRESS, else the cluster started on this machine
        address = os.environ.get("RAY_ADDRESS") or _current_cluster()
        if not address or address == "auto":
            return None
    rest = address[len("ray://") :] if address.startswith("ray://") else address
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit():
        raise JobError(f"--address {address!r}: expected auto or HOST:PORT (e.g. 10.0.0.5:6379)")
    return host, int(port)


def _current_cluster() -> str | None:
    """The GCS address of the cluster ``ray start`` last started on this machine."""
    try:
        return Path("/tmp/ray/ray_current_cluster").read_text().split()[0]
    except (OSError, IndexError):
        return None


def cluster_reachable(address: str | None, timeout_s: float = 3.0) -> bool:
    """Whether the cluster's port accepts a TCP connection now (True where there is no port
    to ask: the embedded Ray, ``auto``)."""
    end = cluster_endpoint(address)
    if end is None:
        return True
    try:
        socket.create_connection(end, timeout=timeout_s).close()
        return True
    except OSError:
        return False
