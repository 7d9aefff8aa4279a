"""API keys: who a request comes from, and what it may do.

A key has a name and a role. A ``client`` key uses the sessions it created (another key's are 404 to
it, as if they did not exist); an ``admin`` key uses every session and may list them. The server keeps
only each key's sha256 digest, read from a keys file (``api_keys_file``), one key a line::

    # name   role    sha256 of the key (64 hex digits)
    alice    client  sha256:5d41402abc4b2a76b9719d911017c592...
    ops      admin   sha256:7d793037a0760186574b0282f2f435e7...

or the same entries as ``NAME:ROLE:sha256:HEX`` in a comma-separated list (``api_keys``). The single
``api_key`` of earlier versions is an admin key named ``default``. A request's key is looked up by the
digest of what it sent, compared with every entry in constant time (``hmac.compare_digest``).
``parco keygen NAME [--admin] [--file KEYS]`` makes a random key and its entry; a keys file that cannot
be read or has a bad line stops the server from starting, naming the line.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import re
import secrets
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from parco.service.settings import Settings

Role = Literal["client", "admin"]
CLIENT: Role = "client"
ADMIN: Role = "admin"
ROLES: tuple[Role, ...] = (CLIENT, ADMIN)
DEFAULT_NAME = "default"
"""The name of ``api_key``'s key (an admin key: the one key of earlier versions could do anything)."""
KEY_PREFIX = "parco_"
"""How a generated key begins (secret scanners and people can tell what it is)."""
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@-]{0,63}")
DIGEST = re.compile(r"sha256:([0-9a-f]{64})")


class KeyFileError(ValueError):
    """The keys (file, list or single key) cannot be used; the message names the source and the line."""


@dataclass(frozen=True)
class Key:
    """One API key as the server knows it: its name, its role and the sha256 of the key itself."""

    name: str
    """Who holds it; the owner recorded on the sessions it creates (and in the access log)."""
    role: Role
    digest: bytes = field(repr=False)

    @property
    def admin(self) -> bool:
        return self.role == ADMIN


Caller = Key | None
"""Who a request comes from: its key, or None on a service without keys (anyone may do anything)."""


def may_use(caller: Caller, owner: str | None) -> bool:
    """Whether ``caller`` may use a session owned by ``owner``: on an open service anyone, else an admin
    key or the key that created it (a session made without keys belongs to no client key)."""
    return caller is None or caller.admin or caller.name == owner


def may_list(caller: Caller) -> bool:
    """Whether ``caller`` may list every session: an admin key, or anyone on an open service."""
    return caller is None or caller.admin


def digest_of(key: str) -> bytes:
    return hashlib.sha256(key.encode()).digest()


def new_key() -> str:
    """A random key: 256 bits, URL-safe, with ``KEY_PREFIX``."""
    return KEY_PREFIX + secrets.token_urlsafe(32)


def entry(name: str, role: Role, key: str) -> str:
    """The keys-file line of ``key`` (its digest, never the key)."""
    return f"{name} {role} sha256:{digest_of(key).hex()}"


def parse_entry(name: str, role: str, digest: str, where: str) -> Key:
    """One entry's three fields -> a ``Key``; ``KeyFileError`` naming ``where`` and the problem."""
    if not NAME.fullmatch(name):
        raise KeyFileError(
            f"{where}: key name {name!r} must be 1-64 letters, digits or . _ @ - (starting with a letter "
            "or digit)"
        )
    if role not in ROLES:
        raise KeyFileError(f"{where}: role of {name!r} must be one of {list(ROLES)}, got {role!r}")
    m = DIGEST.fullmatch(digest)
    if m is None:
        raise KeyFileError(
            f"{where}: digest of {name!r} must be 'sha256:' and 64 lowercase hex digits (the key's sha256, "
            f"as 'parco keygen' writes it), got {digest[:80]!r}"
        )
    return Key(name, ADMIN if role == ADMIN else CLIENT, bytes.fromhex(m.group(1)))


def read_keys_file(path: Path) -> list[Key]:
    """The keys of a keys file: ``NAME ROLE sha256:HEX`` a line; blank lines and ``#`` comments skipped."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise KeyFileError(f"api_keys_file {str(path)!r} cannot be read: {e}") from None
    keys = []
    for n, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        where = f"{path}:{n}"
        if len(words) != 3:
            raise KeyFileError(
                f"{where}: expected 'NAME ROLE sha256:HEX' (3 fields), got {len(words)} fields"
            )
        keys.append(parse_entry(*words, where=where))
    return keys


def parse_key_list(text: str) -> list[Key]:
    """The keys of ``api_keys``: comma-separated ``NAME:ROLE:sha256:HEX`` entries."""
    keys = []
    for n, item in enumerate(text.split(","), start=1):
        item = item.strip()
        if not item:
            continue
        parts = item.split(":", 2)
        where = f"api_keys entry {n}"
        if len(parts) != 3:
            raise KeyFileError(f"{where}: expected 'NAME:ROLE:sha256:HEX', got {len(parts)} fields")
        keys.append(parse_entry(*parts, where=where))
    return keys


class KeyRing:
    """The keys a service accepts (possibly none: then it is open). Names and keys are unique."""

    def __init__(self, keys: Iterable[Key] = ()):
        self.keys = tuple(keys)
        names: set[str] = set()
        digests: set[bytes] = set()
        for k in self.keys:
            if k.name in names:
                raise KeyFileError(
                    f"key name {k.name!r} is given twice (names are unique; {DEFAULT_NAME!r} is api_key's)"
                )
            if k.digest in digests:
                raise KeyFileError(f"key {k.name!r} has the same digest as another key: one key, two names")
            names.add(k.name)
            digests.add(k.digest)

    @classmethod
    def from_settings(cls, settings: Settings) -> KeyRing:
        """Every key the settings name: ``api_key`` (admin "default"), ``api_keys_file``, ``api_keys``."""
        keys = []
        if settings.api_key is not None:
            secret = settings.api_key.get_secret_value()
            if not secret.strip():
                raise KeyFileError("api_key is empty; unset it, or give a key")
            keys.append(Key(DEFAULT_NAME, ADMIN, digest_of(secret)))
        if settings.api_keys_file is not None:
            file_keys = read_keys_file(settings.api_keys_file)
            if not file_keys:
                raise KeyFileError(
                    f"api_keys_file {str(settings.api_keys_file)!r} has no keys (it would leave the "
                    "service open); add one with 'parco keygen NAME --file ...'"
                )
            keys += file_keys
        if settings.api_keys is not None:
            keys += parse_key_list(settings.api_keys)
        return cls(keys)

    def __bool__(self) -> bool:
        return bool(self.keys)

    def __len__(self) -> int:
        return len(self.keys)

    def identify(self, token: str) -> Key | None:
        """The key whose digest is the digest of ``token``, or None. Every entry is compared, each in
        constant time, so the time taken says nothing about which (if any) matched."""
        if not token:
            return None
        digest = digest_of(token)
        found = None
        for k in self.keys:
            if hmac.compare_digest(digest, k.digest):
                found = k
        return found


# ---- parco keygen -------------------------------------------------------------------------------------


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``parco keygen`` on a ``parco`` subparsers object."""
    p = subparsers.add_parser(
        "keygen",
        help="make a random API key and its keys-file entry",
        description="Make a random API key for NAME. The key is printed once, for its holder; the server "
        "keeps only its digest, in the entry 'NAME ROLE sha256:HEX' (a line of PARCO_API_KEYS_FILE, or "
        "NAME:ROLE:sha256:HEX in PARCO_API_KEYS). Restart the server to use new entries.",
    )
    p.add_argument("name", help="who holds the key (1-64 letters, digits or . _ @ -)")
    p.add_argument("--admin", action="store_true", help="an admin key: every session, and GET /v1/sessions")
    p.add_argument("--file", type=Path, default=None, help="append the entry to this keys file")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> None:
    role: Role = ADMIN if args.admin else CLIENT
    key = new_key()
    line = entry(args.name, role, key)
    parse_entry(args.name, role, line.rsplit(" ", 1)[1], where="keygen")  # the name's rules, first
    if args.file is None:
        print(f"# API key of {args.name} ({role}); shown once: the server keeps only its digest")
        print(key)
        print("# its entry: a line of the keys file (PARCO_API_KEYS_FILE)")
        print(line)
        return
    path: Path = args.file
    existing = read_keys_file(path) if path.exists() else []
    if any(k.name == args.name for k in existing):
        raise KeyFileError(f"{path} already has a key named {args.name!r}")
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    with path.open("a", encoding="utf-8") as f:
        f.write(("" if not text or text.endswith("\n") else "\n") + line + "\n")
    print(f"# API key of {args.name} ({role}); shown once: {path} has only its digest", file=sys.stderr)
    print(key)


def _standalone(argv: list[str] | None = None) -> None:
    """``python -m parco.service.keys NAME [--admin] [--file KEYS]``."""
    parser = argparse.ArgumentParser(prog="python -m parco.service.keys")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    args = parser.parse_args(["keygen", *(sys.argv[1:] if argv is None else argv)])
    try:
        args.func(args)
    except KeyFileError as e:
        sys.exit(f"parco keygen: {e}")


if __name__ == "__main__":
    _standalone()


__all__ = [
    "ADMIN",
    "CLIENT",
    "DEFAULT_NAME",
    "ROLES",
    "Caller",
    "Key",
    "KeyFileError",
    "KeyRing",
    "Role",
    "add_parser",
    "digest_of",
    "entry",
    "may_list",
    "may_use",
    "new_key",
    "parse_key_list",
    "read_keys_file",
]
