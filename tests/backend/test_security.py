"""Password hashing and session tokens (backend/core/security.py)."""

from __future__ import annotations

import base64
import hashlib

from backend.core import security


def test_hash_is_self_describing_and_salted():
    encoded = security.hash_password("correct horse battery")
    prefix, n, r, p, salt, digest = encoded.split("$")
    assert (prefix, int(n), int(r), int(p)) == ("scrypt", 2**14, 8, 1)
    assert len(base64.b64decode(salt)) == 16
    # An independent computation of the same scrypt from the stored parameters.
    expected = hashlib.scrypt(b"correct horse battery", salt=base64.b64decode(salt), n=2**14, r=8, p=1,
                              maxmem=64 * 2**20, dklen=32)
    assert base64.b64decode(digest) == expected
    assert security.hash_password("correct horse battery") != encoded  # a fresh salt each time


def test_verify_accepts_only_the_password():
    encoded = security.hash_password("correct horse battery")
    assert security.verify_password("correct horse battery", encoded)
    assert not security.verify_password("correct horse batterY", encoded)
    assert not security.verify_password("", encoded)


def test_verify_honours_the_stored_parameters():
    salt = b"0123456789abcdef"
    digest = hashlib.scrypt(b"pw with n=2^10", salt=salt, n=2**10, r=4, p=2, dklen=24)
    encoded = f"scrypt$1024$4$2${base64.b64encode(salt).decode()}${base64.b64encode(digest).decode()}"
    assert security.verify_password("pw with n=2^10", encoded)
    assert not security.verify_password("pw with n=2^11", encoded)


def test_malformed_hashes_never_match():
    good = security.hash_password("correct horse battery")
    parts = good.split("$")
    for bad in ("", "plain", "bcrypt$" + "$".join(parts[1:]), "$".join(parts[:5]),
                "$".join([parts[0], "1000", *parts[2:]]),  # n not a power of two
                "$".join([*parts[:4], "!!!", parts[5]]),
                "$".join([*parts[:5], ""])):
        assert not security.verify_password("correct horse battery", bad), bad


def test_session_tokens_are_random_and_hashed():
    tokens = {security.new_session_token() for _ in range(100)}
    assert len(tokens) == 100
    token = tokens.pop()
    assert len(token) == 43 and len(base64.urlsafe_b64decode(token + "=")) == 32
    assert security.hash_token(token) == hashlib.sha256(token.encode()).hexdigest()
    assert len(security.hash_token(token)) == 64 and security.hash_token(token) != token
