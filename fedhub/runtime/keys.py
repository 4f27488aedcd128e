"""CURVE keys for `tcp://` endpoints (`fedhub keys DIR`).

Layout of DIR (0700): `server.key` / `server.key_secret` (every actor's ROUTER),
`client.key` / `client.key_secret` (every caller), and `authorized/` with the public keys of
clients that may call. Copy DIR to every host of a run; a caller without an authorized key
cannot complete the handshake, so no call reaches the actor.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path
from typing import NamedTuple


class Keys(NamedTuple):
    """The key material of a run, loaded from a keys directory."""

    server_public: bytes
    server_secret: bytes
    client_public: bytes
    client_secret: bytes
    authorized: frozenset[bytes]


def generate_keys(directory: str | os.PathLike, overwrite: bool = False) -> Path:
    """Create the server and client keypairs and `authorized/` in `directory` (made if missing);
    returns it. `NotADirectoryError` (its `filename` the culprit) when `directory`, or the
    nearest of its parents that exists, is a file; `FileExistsError` when it holds keys."""
    import zmq.auth

    d = Path(directory)
    for p in (d, *d.parents):  # the nearest that exists must be a folder to make `d` in
        if p.exists():
            if not p.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "not a directory", str(p))
            break
    if (d / "server.key_secret").exists() and not overwrite:
        raise FileExistsError(f"{d} already holds keys (pass overwrite=True to replace them)")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    for name in ("server", "client"):
        zmq.auth.create_certificates(str(d), name)
        os.chmod(d / f"{name}.key_secret", 0o600)
    auth = d / "authorized"
    auth.mkdir(exist_ok=True)
    shutil.copy(d / "client.key", auth / "client.key")
    return d


def load_keys(directory: str | os.PathLike) -> Keys:
    """Load a keys directory made by `generate_keys`."""
    import zmq.auth

    d = Path(directory)
    try:
        spub, ssec = zmq.auth.load_certificate(str(d / "server.key_secret"))
        cpub, csec = zmq.auth.load_certificate(str(d / "client.key_secret"))
    except (OSError, ValueError) as exc:
        raise FileNotFoundError(f"no usable CURVE keys in {d} (run `fedhub keys {d}`): {exc}") \
            from None
    authorized = frozenset(zmq.auth.load_certificates(str(d / "authorized")))
    return Keys(spub, ssec, cpub, csec, authorized)
