"""Server settings, read from ``CROPFOLLOW_*`` environment variables (or a ``.env`` file)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEV_SECRET = "dev-insecure-secret"  # accepted only with dev_mode on
PLACEHOLDERS = {"", "changeme", "change-me", "secret", "placeholder", "todo", DEV_SECRET}
MIN_SECRET_CHARS = 32  # 32 characters of a token_urlsafe secret carry ~190 bits
# A random secret of 32+ characters from token_urlsafe's 64 symbols has ~25 distinct ones
# (expected distinct of 32 draws from 64: 64 * (1 - (63/64)**32) = 25.0); 16 refuses
# "aaaa…", "abcabc…" and typed phrases while never refusing a generated secret in practice.
MIN_SECRET_DISTINCT_CHARS = 16
MAKE_SECRET = (
    'e.g. `export CROPFOLLOW_SECRET=$(python -c "import secrets; '
    'print(secrets.token_urlsafe(32))")`'
)


class SettingsError(ValueError):
    """Settings that must not be run with; the message says which and how to fix it."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CROPFOLLOW_", env_file=".env", extra="ignore")

    db: Path = Field(default=Path("cropfollow.db"), description="the SQLite database file")
    data_dir: Path | None = Field(
        default=None, description="where model packages are kept (default: beside the database)"
    )
    clips_dir: Path | None = Field(
        default=None,
        description="where uploaded clips are kept (default: beside the database, clips/)",
    )
    trusted_keys: list[Path] = Field(
        default_factory=list,
        description="model-signing public keys (PEM files) whose packages may be uploaded",
    )
    secret: str = Field(
        default=DEV_SECRET,
        description="keys the hashes of access tokens and robot keys; keep it secret",
    )
    dev_mode: bool = Field(default=False, description="allow the development secret")
    token_ttl_s: int = Field(default=12 * 3600, ge=60, description="access-token lifetime")
    stale_after_s: float = Field(default=10.0, gt=0, description="robot seen within: online")
    offline_after_s: float = Field(default=60.0, gt=0, description="robot unseen longer: offline")
    max_upload_bytes: int = Field(default=200 * 1024 * 1024, ge=1024)
    # A clip is ~15 s of JPEG frames (docs/flywheel.md): 64 MiB leaves room for 450 frames
    # (30 Hz) of up to ~145 KB each, well above a 320x240 frame at quality 85.
    max_clip_bytes: int = Field(
        default=64 * 1024 * 1024, ge=1024, description="largest clip file accepted, bytes"
    )
    # Logins (app/services/logins.py). GitLab's defaults for the lockout: 10 failed logins
    # lock an account for 10 minutes (docs.gitlab.com, "Locked users").
    login_max_failures: int = Field(
        default=10,
        ge=1,
        description="failed logins in a row, one account from one address, "
        "before that pair is locked out",
    )
    login_lockout_s: float = Field(
        default=600.0, gt=0, description="how long a lockout lasts; also the counting window"
    )
    login_account_max_failures: int = Field(
        default=50,
        ge=1,
        description="failed logins for one account from all addresses within "
        "the window before new addresses are refused for it",
    )
    login_address_max_failures: int = Field(
        default=100,
        ge=1,
        description="failed logins from one address, any accounts, within "
        "the window before the address is refused",
    )
    # One at a time: on the 2-core server this project targets, a second concurrent argon2
    # (64 MiB, memory-bound) left the e-stop path less than a core; one hash is ~0.3 s, so
    # one slot still logs in ~3 people a second. Raise it on a bigger machine.
    password_hash_slots: int = Field(
        default=1, ge=1, le=64, description="password hashes (argon2id, 64 MiB each) at once"
    )
    password_hash_wait_s: float = Field(
        default=0.5, ge=0, le=30, description="how long a login waits for a hash slot; then 429"
    )
    # A tarpit: answered at once, a flooding client that retries on the answer came back ~300
    # times a second and held the e-stop p99 over 200 ms (docs/security.md, the login flood).
    login_refused_hold_s: float = Field(
        default=1.0,
        ge=0,
        le=30,
        description="a login refused for too many attempts is answered after this long",
    )

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if not self.dev_mode and (
            self.secret.strip().lower() in PLACEHOLDERS or len(self.secret) < MIN_SECRET_CHARS
        ):
            raise SettingsError(
                "CROPFOLLOW_SECRET is unset or a placeholder; set it to a long random value, "
                f"{MAKE_SECRET}, or set CROPFOLLOW_DEV_MODE=1 on a laptop"
            )
        if not self.dev_mode and len(set(self.secret)) < MIN_SECRET_DISTINCT_CHARS:
            raise SettingsError(
                f"CROPFOLLOW_SECRET has only {len(set(self.secret))} different characters "
                f"(at least {MIN_SECRET_DISTINCT_CHARS} wanted): it looks typed or repeated, "
                f"not random; make a random one, {MAKE_SECRET}"
            )
        if self.offline_after_s <= self.stale_after_s:
            raise SettingsError(
                f"CROPFOLLOW_OFFLINE_AFTER_S ({self.offline_after_s}) must exceed "
                f"CROPFOLLOW_STALE_AFTER_S ({self.stale_after_s})"
            )
        for key in self.trusted_keys:
            if not key.is_file():
                raise SettingsError(
                    f"trusted key {key} (CROPFOLLOW_TRUSTED_KEYS) does not exist; give the path "
                    "of a public key made by `cropfollow keys generate`"
                )
        return self

    @property
    def models_dir(self) -> Path:
        return (self.data_dir or self.db.resolve().parent / "models").resolve()

    @property
    def clips_root(self) -> Path:
        return (self.clips_dir or self.db.resolve().parent / "clips").resolve()


def load_settings(**overrides: object) -> Settings:
    """Settings from the environment and ``overrides``; SettingsError with plain messages."""
    from pydantic import ValidationError

    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg'].removeprefix('Value error, ')}"
            for e in exc.errors()
        )
        raise SettingsError(problems) from None
