"""Password hashing, session tokens and token hashing (DESIGN §9).

Passwords are hashed with scrypt (RFC 7914) and stored as a self-describing
string ``scrypt$<n>$<r>$<p>$<salt, base64>$<hash, base64>``, so the cost can be
raised later without breaking stored hashes. Session tokens are 32 random
bytes, URL-safe base64; only their SHA-256 is stored, so a copy of the database
does not let anyone log in.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import secrets

# scrypt cost: N = 2**14, r = 8 needs 128·N·r = 16 MiB and ~50 ms per hash.
SCRYPT_N = 2**14
SCRYPT_R = 8
SCRYPT_P = 1
SALT_BYTES = 16
HASH_BYTES = 32
# Above what the parameters need, below what a hostile stored hash could ask for.
SCRYPT_MAXMEM = 64 * 1024 * 1024
TOKEN_BYTES = 32
_PREFIX = "scrypt"


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _scrypt(password: str, salt: bytes, n: int, r: int, p: int, length: int) -> bytes:
    return hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p,
                          maxmem=SCRYPT_MAXMEM, dklen=length)


def hash_password(password: str) -> str:
    """``scrypt$n$r$p$salt_b64$hash_b64`` for ``password``, with a fresh 16-byte salt."""
    salt = secrets.token_bytes(SALT_BYTES)
    digest = _scrypt(password, salt, SCRYPT_N, SCRYPT_R, SCRYPT_P, HASH_BYTES)
    return "$".join((_PREFIX, str(SCRYPT_N), str(SCRYPT_R), str(SCRYPT_P), _b64(salt), _b64(digest)))


def verify_password(password: str, encoded: str) -> bool:
    """Whether ``password`` matches ``encoded``, compared in constant time.

    A malformed ``encoded`` string (or parameters scrypt refuses) never matches.
    """
    parts = encoded.split("$")
    if len(parts) != 6 or parts[0] != _PREFIX:
        return False
    try:
        n, r, p = (int(v) for v in parts[1:4])
        salt = base64.b64decode(parts[4], validate=True)
        expected = base64.b64decode(parts[5], validate=True)
        actual = _scrypt(password, salt, n, r, p, len(expected))
    except (ValueError, binascii.Error):
        return False
    return hmac.compare_digest(actual, expected)


def new_session_token() -> str:
    """A random bearer token (32 bytes, URL-safe base64, 43 characters)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def hash_token(token: str) -> str:
    """The SHA-256 of a session token, 64 lowercase hex digits: what the database keeps."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()
