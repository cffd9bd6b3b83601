"""Which passwords people may choose: long enough, not common, not simple, not their name.

The rules of Django's default validators (MinimumLength, Common, Numeric,
UserAttributeSimilarity), with Django's list of common passwords. Checked when a user is
created or their password set, by the API and by `cropfollow server add-user`.
"""

from __future__ import annotations

import gzip
import re
from difflib import SequenceMatcher
from functools import cache
from importlib import resources

from app.security import MIN_PASSWORD_CHARS

# app/data/common-passwords.txt.gz: Django 5.2.20's django/contrib/auth/common-passwords.txt.gz
# (`pip download django==5.2.20 --no-deps`), 19,640 lower-case passwords; BSD-3-Clause,
# Copyright (c) Django Software Foundation and individual contributors; sha256
# 3c1baed62596de36860824eb3f436d5932d37ca8b06e59df78f5a44ec175afe4.
COMMON_PASSWORDS_FILE = "common-passwords.txt.gz"
MIN_DISTINCT_CHARS = 5  # "aaaaaaaaaa" or "abababababab" is long but guessed at once
MAX_SIMILARITY = 0.7  # Django's UserAttributeSimilarityValidator default (difflib ratio)
ACCEPTED = (
    f"choose at least {MIN_PASSWORD_CHARS} characters, not all digits, not a well-known "
    "password and unlike the user name: a few unrelated words, e.g. 'barn tractor lemon "
    "seven', are easy to type and hard to guess"
)


class WeakPasswordError(ValueError):
    """A password refused by the rules; the message says why and what would be accepted."""


@cache
def common_passwords() -> frozenset[str]:
    data = resources.files("app.data").joinpath(COMMON_PASSWORDS_FILE).read_bytes()
    return frozenset(gzip.decompress(data).decode().split())


def check_password(password: str, username: str) -> None:
    """Raise WeakPasswordError if ``password`` may not be ``username``'s."""
    why = _weakness(password, username)
    if why:
        raise WeakPasswordError(f"password refused: {why}; {ACCEPTED}")


def _weakness(password: str, username: str) -> str | None:
    if len(password) < MIN_PASSWORD_CHARS:
        return f"it has {len(password)} characters, fewer than {MIN_PASSWORD_CHARS}"
    if password.isdigit():
        return "it is all digits"
    if len(set(password)) < MIN_DISTINCT_CHARS:
        return f"it has fewer than {MIN_DISTINCT_CHARS} different characters"
    lowered = password.lower()
    if lowered.strip() in common_passwords():
        return "it is on the list of commonly used passwords"
    name = username.lower()
    parts = [p for p in re.split(r"\W+", name) if len(p) >= 3] + [name]
    for part in parts:
        if part in lowered and len(part) * 2 >= len(lowered):
            return "it is mostly the user name"
        if SequenceMatcher(a=lowered, b=part).quick_ratio() >= MAX_SIMILARITY:
            return "it is too similar to the user name"
    return None
