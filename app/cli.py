"""`cropfollow server …`: run the server, migrate its database, add users and robots.

argparse only at import time; each handler imports the server (FastAPI, uvicorn) when it runs.
"""

from __future__ import annotations

import argparse
import getpass
import os
import sys
from pathlib import Path

from cropfollow.cli import Groups, Subparsers


def _settings(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    from app.config import load_settings

    overrides = {"db": args.db} if getattr(args, "db", None) else {}
    return load_settings(**overrides)


def tls_files(cert: Path | None, key: Path | None) -> dict[str, str]:
    """uvicorn's ``ssl_certfile``/``ssl_keyfile`` for ``--tls-cert``/``--tls-key``: both or
    neither, readable, and a certificate and the private key that belongs to it (checked
    here, so a mistake is a sentence, not a traceback from inside uvicorn)."""
    import ssl

    if cert is None and key is None:
        return {}
    if cert is None or key is None:
        raise ValueError(
            "--tls-cert and --tls-key go together: give the server's certificate (PEM) and "
            "its private key (PEM), or neither for plain HTTP (docs/security.md)"
        )
    for flag, path in (("--tls-cert", cert), ("--tls-key", key)):
        if not path.is_file():
            raise ValueError(f"{flag} {path}: no such file")
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(cert, key)
    except ssl.SSLError as exc:
        raise ValueError(
            f"--tls-cert {cert} / --tls-key {key}: not a PEM certificate and its matching "
            f"private key ({exc.reason or exc}); docs/security.md shows how to make them"
        ) from None
    return {"ssl_certfile": str(cert), "ssl_keyfile": str(key)}


def cmd_run(args: argparse.Namespace) -> int:
    import uvicorn

    from app.main import create_app
    from cropfollow.messages import MAX_FRAME_BYTES

    tls = tls_files(args.tls_cert, args.tls_key)
    app = create_app(_settings(args))
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        ws_max_size=MAX_FRAME_BYTES,
        **tls,  # type: ignore[arg-type]
    )
    return 0


def cmd_migrate(args: argparse.Namespace) -> int:
    from app.db import migrate, pending_migrations

    db = _settings(args).db
    if args.dry_run:
        pending = pending_migrations(db) if db.exists() else ["(every migration: no database yet)"]
        print("\n".join(pending) if pending else f"{db}: up to date")
        return 0
    applied = migrate(db)
    print(f"{db}: applied {', '.join(applied)}" if applied else f"{db}: up to date")
    return 0


def cmd_add_user(args: argparse.Namespace) -> int:
    from app.db import Database, migrate
    from app.deps import audit
    from app.services.people import create_user

    settings = _settings(args)
    password = os.environ.get("CROPFOLLOW_NEW_PASSWORD") or (
        getpass.getpass(f"password for {args.name}: ")
        if sys.stdin.isatty()
        else sys.stdin.readline().rstrip("\n")
    )
    migrate(settings.db)
    db = Database(settings.db)
    try:
        with db.write() as conn:
            user = create_user(conn, args.name, args.role, password)
            audit(conn, "cli", "user.create", f"user:{args.name}", role=args.role)
    finally:
        db.close()
    print(f"user {user['name']} ({user['role']}) added, id {user['id']}")
    return 0


def cmd_add_robot(args: argparse.Namespace) -> int:
    from app.db import Database, migrate
    from app.deps import audit
    from app.services.robots import create_robot

    settings = _settings(args)
    migrate(settings.db)
    db = Database(settings.db)
    try:
        with db.write() as conn:
            robot, key = create_robot(conn, args.name, settings.secret)
            audit(conn, "cli", "robot.create", f"robot:{args.name}")
    finally:
        db.close()
    print(f"robot {robot['name']} added, id {robot['id']}", file=sys.stderr)
    print("its key (shown this once; put it on the robot):", file=sys.stderr)
    print(key)
    return 0


def register(sub: Subparsers, groups: Groups) -> None:
    server = sub.add_parser(
        "server",
        help="the fleet server: run it, migrate its database, add users and robots",
        description=(
            "The fleet server (FastAPI over SQLite). Settings come from CROPFOLLOW_* variables: "
            "CROPFOLLOW_DB, CROPFOLLOW_SECRET (required unless CROPFOLLOW_DEV_MODE=1), "
            "CROPFOLLOW_TRUSTED_KEYS (a JSON list of public-key paths); see docs/server.md."
        ),
    )
    s = server.add_subparsers(dest="server_command", metavar="ACTION", required=True)
    p = s.add_parser(
        "run",
        help="serve the API with uvicorn",
        description="Apply pending migrations, then serve /api/v1 with uvicorn.",
    )
    p.add_argument("--host", default="127.0.0.1", help="default 127.0.0.1")
    p.add_argument("--port", type=int, default=8000, help="default 8000")
    p.add_argument("--db", type=Path, help="database file (default: CROPFOLLOW_DB)")
    p.add_argument(
        "--log-level", default="info", choices=("critical", "error", "warning", "info", "debug")
    )
    p.add_argument(
        "--tls-cert",
        type=Path,
        metavar="CERT.pem",
        help="serve HTTPS/WSS with this certificate (PEM; with --tls-key)",
    )
    p.add_argument(
        "--tls-key", type=Path, metavar="KEY.pem", help="the certificate's private key (PEM)"
    )
    p.set_defaults(handler=cmd_run)
    p = s.add_parser(
        "migrate",
        help="apply pending database migrations",
        description="Apply the pending numbered migrations, each in one transaction.",
    )
    p.add_argument("--db", type=Path, help="database file (default: CROPFOLLOW_DB)")
    p.add_argument("--dry-run", action="store_true", help="list pending migrations only")
    p.set_defaults(handler=cmd_migrate)
    p = s.add_parser(
        "add-user",
        help="add a person with a role",
        description=(
            "Add a user. The password is read from CROPFOLLOW_NEW_PASSWORD, or asked for on a "
            "terminal, or read as one line from standard input. It must have 10 characters or "
            "more, not all digits, and not be a common password or like the user name; names "
            "are case-insensitive."
        ),
    )
    p.add_argument("name")
    p.add_argument("--role", required=True, choices=("admin", "agronomist", "viewer"))
    p.add_argument("--db", type=Path, help="database file (default: CROPFOLLOW_DB)")
    p.set_defaults(handler=cmd_add_user)
    p = s.add_parser(
        "add-robot",
        help="register a robot and print its key once",
        description="Register a robot; its key goes to stdout, once, and is stored hashed.",
    )
    p.add_argument("name")
    p.add_argument("--db", type=Path, help="database file (default: CROPFOLLOW_DB)")
    p.set_defaults(handler=cmd_add_robot)
