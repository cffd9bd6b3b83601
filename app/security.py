"""Passwords (argon2id), access tokens and robot keys.

Passwords are chosen by people and so may be weak: argon2id, the memory-hard hash, through
argon2-cffi. Tokens and robot keys are 256-bit random strings made here, so a fast keyed hash
(HMAC-SHA256 with the server secret) is enough at rest and keeps the robot link's
authentication cheap; a stolen database alone cannot be used to forge either.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import Literal, get_args

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError

Role = Literal["viewer", "agronomist", "admin"]  # each may do what the ones before it may
ROLES: tuple[Role, ...] = get_args(Role)
TOKEN_PREFIX = "cft_"
ROBOT_KEY_PREFIX = "cfr_"
MIN_PASSWORD_CHARS = 10


def role_rank(role: Role) -> int:
    return ROLES.index(role)


def hash_password(password: str) -> str:
    if len(password) < MIN_PASSWORD_CHARS:
        raise ValueError(f"a password needs at least {MIN_PASSWORD_CHARS} characters")
    return PasswordHasher().hash(password)


def dummy_password_hash() -> str:
    """A hash of a random password, to verify against when a user does not exist: a wrong
    password then costs the same for a real and an unknown user (names stay unguessable)."""
    return PasswordHasher().hash(secrets.token_urlsafe(32))


def verify_password(stored_hash: str, password: str) -> bool:
    try:
        return PasswordHasher().verify(stored_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def keyed_hash(secret: str, value: str) -> str:
    return hmac.new(secret.encode(), value.encode(), hashlib.sha256).hexdigest()


def new_token() -> str:
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def new_robot_key(robot_id: int) -> str:
    """``cfr_<robot id>_<secret>``: the id lets a request name its robot before the check."""
    return f"{ROBOT_KEY_PREFIX}{robot_id}_{secrets.token_urlsafe(32)}"


ROBOT_ID_MAX_DIGITS = 18  # below 2^63 - 1, SQLite's largest INTEGER (sqlite.org/datatype3.html)


def robot_id_of_key(key: str) -> int | None:
    if not key.startswith(ROBOT_KEY_PREFIX):
        return None
    head, _, rest = key[len(ROBOT_KEY_PREFIX) :].partition("_")
    # ASCII digits only ("²".isdigit() is true but int("²") fails), and few enough for
    # SQLite's 64-bit INTEGER: any other key is simply not a robot key (401, never 500)
    ok = head.isascii() and head.isdigit() and len(head) <= ROBOT_ID_MAX_DIGITS and rest
    return int(head) if ok else None
