"""CURVE key files for the operator interface (zmq.auth certificate format).

Layout used by the service and ``shaketable ctl keygen``::

    keys/server.key           server public key   -> give to every operator console
    keys/server.key_secret    server secret key   -> stays on the service host (mode 0600)
    keys/clients/NAME.key     one public key per allowed console (the allow-list directory)
    NAME.key_secret           each console's own secret key, kept by that console

Pure file handling; no sockets.  Runs on whichever thread calls it, never in the real-time path.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

_Z85_KEY_RE = re.compile(rb"[0-9a-zA-Z.\-:+=^!/*?&<>()\[\]{}@%$#]{40}")


def generate(directory: str | os.PathLike, name: str) -> tuple[Path, Path]:
    """Write ``NAME.key`` (public) and ``NAME.key_secret`` (secret, mode 0600) into
    ``directory`` (made with mode 0700 if absent).  Refuses to overwrite existing keys,
    because replacing a key silently locks out whoever holds the old one."""
    import zmq.auth

    if not re.fullmatch(r"[A-Za-z0-9_.\-]{1,64}", name) or name.startswith("."):
        raise ValueError(f"key name must be 1-64 of [A-Za-z0-9_.-], got {name!r}")
    d = Path(directory)
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    public, secret = d / f"{name}.key", d / f"{name}.key_secret"
    for p in (public, secret):
        if p.exists():
            raise FileExistsError(f"{p} exists; remove it first to make a new key")
    public_s, secret_s = zmq.auth.create_certificates(str(d), name)
    os.chmod(secret_s, 0o600)
    return Path(public_s), Path(secret_s)


def load_keypair(path: str | os.PathLike, need_secret: bool = False) -> tuple[bytes, bytes | None]:
    """(public, secret) z85 keys of a certificate file; ValueError if malformed or, with
    ``need_secret``, if it holds no secret key (a public .key given where a .key_secret is
    needed is the usual mistake, so the message says so)."""
    import zmq.auth

    public, secret = zmq.auth.load_certificate(str(path))
    if not _Z85_KEY_RE.fullmatch(public):
        raise ValueError(f"{path}: public key is not a 40-character z85 key")
    if need_secret and secret is None:
        raise ValueError(f"{path} holds no secret key (use the .key_secret file, not the .key)")
    if secret is not None and not _Z85_KEY_RE.fullmatch(secret):
        raise ValueError(f"{path}: secret key is not a 40-character z85 key")
    return public, secret


def load_public_key(path_or_key: str | bytes | os.PathLike) -> bytes:
    """A z85 public key given literally (40 characters) or as a certificate file path."""
    raw = os.fsencode(path_or_key) if not isinstance(path_or_key, bytes) else path_or_key
    if _Z85_KEY_RE.fullmatch(raw) and not os.path.exists(raw):
        return raw
    return load_keypair(os.fsdecode(raw))[0]


def list_public_keys(directory: str | os.PathLike) -> list[Path]:
    """The allow-list: every ``*.key`` in ``directory`` (what zmq.auth loads)."""
    return sorted(Path(directory).glob("*.key"))
