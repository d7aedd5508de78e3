"""``courtside-server``: the service's command line.

``serve`` (the HTTP server, with a worker thread unless told otherwise), ``worker`` (more workers as separate
processes), ``migrate``, and the administration of ``users``, ``robots`` and ``primitives``. Settings come from
the ``COURTSIDE_*`` environment (docs/server.md). Every command but ``migrate`` refuses to touch a database that
is not at the schema revision of this code.
"""

from __future__ import annotations

import argparse
import getpass
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from datetime import timedelta
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import ValidationError

from courtside import __version__
from server.demo import add_demo_command
from server.settings import Settings

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from courtside.kinematics import RobotModel
    from courtside.refinement import Demonstration
    from server.db import Database
    from server.models import PrimitiveVersion

T = TypeVar("T")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
BAG_SUFFIXES = (".mcap", ".db3", ".bag")
LOGGERS = ("courtside", "server", "uvicorn", "uvicorn.error", "uvicorn.access")
"""The loggers ``serve`` and ``worker`` write from ``LOG_LEVEL`` up (any other logger's from WARNING up)."""


class CommandError(Exception):
    """A command cannot do what was asked; the message is printed and the exit status is 1."""


def _print(*lines: str) -> None:
    for line in lines:
        sys.stdout.write(line + "\n")
    sys.stdout.flush()


# --- settings and database ---------------------------------------------------------------------------------------


def load_settings() -> Settings:
    return Settings()


def _database(settings: Settings) -> Database:
    """The database, checked to be at this code's schema revision (modules are imported here, not at start-up,
    so that ``--help`` stays fast)."""
    from server.db import Database, SchemaOutOfDateError, check_revision

    database = Database.from_settings(settings)
    try:
        check_revision(database.engine)
    except SchemaOutOfDateError as exc:
        database.dispose()
        raise CommandError(str(exc)) from exc
    return database


# --- serve, worker, migrate --------------------------------------------------------------------------------------


def serve_options(settings: Settings, *, host: str, port: int) -> dict[str, Any]:
    """The keyword arguments of ``uvicorn.run`` for ``serve``.

    uvicorn would believe ``X-Forwarded-For`` from 127.0.0.1 (or ``FORWARDED_ALLOW_IPS``) unless told otherwise,
    so that any local proxy could choose the client address the login lockout counts by. Forwarded headers are
    believed only from the proxies in ``settings.trusted_proxies``, and not at all when it is empty.
    """
    proxies = settings.trusted_proxy_list
    return {
        "host": host,
        "port": port,
        "log_config": None,
        "access_log": False,
        "proxy_headers": bool(proxies),
        "forwarded_allow_ips": proxies,
    }


def cmd_serve(args: argparse.Namespace, settings: Settings) -> int:
    import uvicorn

    from courtside.logs import configure_logging
    from server.app import create_app
    from server.db import upgrade

    if args.migrate:
        upgrade(settings.database_url)
    if args.no_worker:
        settings = settings.model_copy(update={"embedded_worker": False})
    database = _database(settings)
    configure_logging(settings.log_level, settings.log_format, loggers=LOGGERS)
    app = create_app(settings, database=database)
    worker = "with an embedded worker" if settings.embedded_worker else "without a worker"
    _print(f"courtside-server {__version__} on http://{args.host}:{args.port} ({worker}); Ctrl-C stops it")
    try:
        uvicorn.run(app, **serve_options(settings, host=args.host, port=args.port))
    finally:
        database.dispose()
    return EXIT_OK


def cmd_worker(args: argparse.Namespace, settings: Settings) -> int:
    from courtside.logs import configure_logging
    from server.jobs import Worker, limit_blas_threads

    database = _database(settings)
    configure_logging(settings.log_level, settings.log_format, loggers=LOGGERS)
    limit_blas_threads()
    stop = threading.Event()

    def request_stop(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    worker = Worker(database, settings, name=args.name)
    _print(f"worker {worker.name} running {', '.join(sorted(worker.kinds)) or 'no'} jobs; SIGTERM or Ctrl-C stops it")
    try:
        worker.run_forever(stop)
    finally:
        database.dispose()
    _print(f"worker {worker.name} stopped")
    return EXIT_OK


def cmd_migrate(args: argparse.Namespace, settings: Settings) -> int:
    from server.db import Database, current_revision, upgrade

    database = Database.from_settings(settings)
    try:
        before = current_revision(database.engine)
        upgrade(settings.database_url, args.revision)
        after = current_revision(database.engine)
    finally:
        database.dispose()
    if before == after:
        _print(f"the database is already at revision {after}")
    else:
        _print(f"migrated the database from {before or 'empty'} to revision {after}")
    return EXIT_OK


# --- users and robots --------------------------------------------------------------------------------------------


def _password(args: argparse.Namespace) -> str:
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\n")
    elif sys.stdin.isatty():
        password = getpass.getpass("password: ")
        if getpass.getpass("again: ") != password:
            raise CommandError("the two passwords differ")
    else:
        raise CommandError("stdin is not a terminal: pass --password-stdin and write the password to stdin")
    from courtside.schemas import MIN_PASSWORD_LENGTH

    if len(password) < MIN_PASSWORD_LENGTH:
        raise CommandError(f"the password must be at least {MIN_PASSWORD_LENGTH} characters long")
    return password


def _problem(action: Callable[[], T]) -> T:
    from server.errors import ProblemError

    try:
        return action()
    except ProblemError as exc:
        raise CommandError(exc.detail) from exc


def cmd_users_create(args: argparse.Namespace, settings: Settings) -> int:
    from server import accounts
    from server.audit import CLI

    password = _password(args)
    database = _database(settings)

    def run() -> int:
        with database.transaction() as session:
            user = accounts.create_user(session, username=args.username, password=password, role=args.role, actor=CLI)
            _print(f"created user {user.username} (id {user.id}, role {user.role})")
        return EXIT_OK

    return _problem(run)


def cmd_users_list(args: argparse.Namespace, settings: Settings) -> int:
    import sqlalchemy as sa

    from server.models import User

    database = _database(settings)
    with database.reading() as session:
        users = session.execute(sa.select(User.id, User.username, User.role, User.active).order_by(User.id)).all()
    _print(f"{'id':>5}  {'username':<24} {'role':<10} active")
    _print(*(f"{u.id:>5}  {u.username:<24} {u.role:<10} {'yes' if u.active else 'no'}" for u in users))
    _print(f"{len(users)} user(s)")
    return EXIT_OK


def cmd_users_set_role(args: argparse.Namespace, settings: Settings) -> int:
    from server import accounts
    from server.audit import CLI

    database = _database(settings)

    def run() -> int:
        with database.transaction() as session:
            user = accounts.user_by_name(session, args.username)
            old = user.role
            accounts.update_user(session, user, actor=CLI, role=args.role)
            _print(
                f"user {user.username}: role {old} -> {user.role}" if old != user.role else f"{user.username} is {old}"
            )
        return EXIT_OK

    return _problem(run)


def cmd_users_reactivate(args: argparse.Namespace, settings: Settings) -> int:
    from server import accounts
    from server.audit import CLI

    database = _database(settings)

    def run() -> int:
        with database.transaction() as session:
            user = accounts.user_by_name(session, args.username)
            if user.active:
                _print(f"user {user.username} is already active")
                return EXIT_OK
            accounts.update_user(session, user, actor=CLI, active=True)
            _print(f"user {user.username} is active again")
        return EXIT_OK

    return _problem(run)


def _show_token(kind: str, owner: str, token_id: int, name: str, secret: str) -> None:
    _print(f"token {token_id} ({name!r}) for {kind} {owner}; it is shown only now, store it:", secret)


def cmd_users_token(args: argparse.Namespace, settings: Settings) -> int:
    from server import accounts
    from server.audit import CLI

    database = _database(settings)
    expires = timedelta(hours=args.expires_hours) if args.expires_hours is not None else None

    def run() -> int:
        with database.transaction() as session:
            user = accounts.user_by_name(session, args.username)
            issued = accounts.issue_user_token(
                session, settings.secret_key.get_secret_value(), user, name=args.name, actor=CLI, expires_in=expires
            )
        _show_token("user", args.username, issued.row.id, args.name, issued.secret)
        return EXIT_OK

    return _problem(run)


def cmd_robots_create(args: argparse.Namespace, settings: Settings) -> int:
    from server import accounts
    from server.audit import CLI

    urdf = Path(args.urdf).read_text(encoding="utf-8") if args.urdf else None
    database = _database(settings)

    def run() -> int:
        with database.transaction() as session:
            robot = accounts.create_robot(session, name=args.name, urdf=urdf, actor=CLI)
            source = args.urdf or "the bundled URDF"
            _print(f"created robot {robot.name} (id {robot.id}) from {source} (sha256 {robot.urdf_sha256[:12]}…)")
        return EXIT_OK

    return _problem(run)


def cmd_robots_token(args: argparse.Namespace, settings: Settings) -> int:
    from server import accounts
    from server.audit import CLI

    database = _database(settings)

    def run() -> int:
        with database.transaction() as session:
            robot = accounts.robot_by_name(session, args.name)
            issued = accounts.issue_robot_token(
                session, settings.secret_key.get_secret_value(), robot, name=args.token_name, actor=CLI
            )
        _show_token("robot", args.name, issued.row.id, args.token_name, issued.secret)
        return EXIT_OK

    return _problem(run)


# --- primitives --------------------------------------------------------------------------------------------------


def _publish_if_safe(session: Session, version: PrimitiveVersion, *, publish: bool) -> int:
    from server import versions
    from server.audit import CLI

    safety = version.safety
    if not safety.get("ok"):
        problems = "; ".join(
            f"{v['joint']} {v['quantity']} {v['value']:.3g} beyond {v['limit']:.3g} at phase {v['phase']:.2f}"
            for v in safety.get("violations", [])
        )
        _print(f"version {version.version} failed the safety gate and stays a candidate: {problems}")
        return EXIT_FAILED
    if publish:
        versions.publish(session, version.id, actor=CLI, require_approval=False)
        _print(f"published version {version.version} (id {version.id})")
    return EXIT_OK


def cmd_primitives_import(args: argparse.Namespace, settings: Settings) -> int:
    from server import accounts, versions
    from server.audit import CLI
    from server.robots import robot_model

    document = Path(args.file).read_text(encoding="utf-8")
    database = _database(settings)

    def run() -> int:
        with database.transaction() as session:
            robot = accounts.robot_by_name(session, args.robot)
            version = versions.import_version(
                session, robot_id=robot.id, document=document, model=robot_model(robot.urdf), actor=CLI, note=args.note
            )
            _print(
                f"imported {args.file} as version {version.version} (id {version.id}) of robot {robot.name}, "
                f"checksum {version.checksum[:12]}…"
            )
            return _publish_if_safe(session, version, publish=args.publish)

    return _problem(run)


def _demonstrations(bag_dir: Path, model: RobotModel) -> list[Demonstration]:
    from courtside.bags import TOPIC_EVENTS, TOPIC_JOINT_STATES, BagError, lab_geometry, read_bag
    from courtside.refinement import Demonstration
    from courtside.segment import segment_stroke

    paths = sorted(p for p in bag_dir.iterdir() if p.is_file() and p.suffix in BAG_SUFFIXES)
    if len(paths) < 2:
        raise CommandError(f"{bag_dir} holds {len(paths)} bag file(s) ({', '.join(BAG_SUFFIXES)}); need at least 2")
    demos = []
    for path in paths:
        try:
            recording = read_bag(path, topics=(TOPIC_JOINT_STATES, TOPIC_EVENTS))
            plane = lab_geometry(recording).hit_plane
            segment = segment_stroke(recording.joint_states, model=model, hit_plane=plane)
        except (BagError, ValueError) as exc:
            raise CommandError(f"{path.name}: {exc}") from exc
        demos.append(Demonstration(segment.times, segment.positions, segment.hit_phase))
    return demos


def cmd_primitives_fit(args: argparse.Namespace, settings: Settings) -> int:
    from courtside.refinement import fit_primitive
    from server import accounts, versions
    from server.audit import CLI
    from server.robots import robot_model

    bag_dir = Path(args.bag_dir)
    if not bag_dir.is_dir():
        raise CommandError(f"{bag_dir} is not a directory")
    database = _database(settings)

    def find_robot() -> tuple[int, str]:
        with database.reading() as session:
            robot = accounts.robot_by_name(session, args.robot)
            return robot.id, robot.urdf

    robot_id, urdf = _problem(find_robot)
    model = robot_model(urdf)
    demos = _demonstrations(bag_dir, model)
    try:
        primitive, fit = fit_primitive(demos, n_basis=args.n_basis, max_iter=args.max_iter)
    except ValueError as exc:
        raise CommandError(f"the demonstrations cannot be fitted: {exc}") from exc
    _print(
        f"fitted {len(demos)} demonstrations from {bag_dir}: {fit.n_iterations} EM iterations "
        f"({'converged' if fit.converged else 'not converged'}), duration {primitive.duration:.3f} s, "
        f"hit phase {primitive.hit_phase:.3f}"
    )

    def run() -> int:
        with database.transaction() as session:
            version = versions.create_version(
                session,
                robot_id=robot_id,
                primitive=primitive,
                source="fit",
                safety=versions.safety_report(primitive, model),
                actor=CLI,
                fit={
                    "n_demos": len(demos),
                    "log_likelihoods": [float(x) for x in fit.log_likelihoods],
                    "n_iterations": int(fit.n_iterations),
                    "converged": bool(fit.converged),
                },
                note=f"fitted from {len(demos)} demonstrations",
            )
            _print(f"stored version {version.version} (id {version.id}) of robot {args.robot}")
            return _publish_if_safe(session, version, publish=not args.no_publish)

    return _problem(run)


def cmd_primitives_list(args: argparse.Namespace, settings: Settings) -> int:
    import sqlalchemy as sa

    from server import accounts
    from server.models import PrimitiveVersion, Robot

    database = _database(settings)

    def run() -> int:
        with database.reading() as session:
            statement = (
                sa.select(
                    PrimitiveVersion.id,
                    Robot.name,
                    PrimitiveVersion.version,
                    PrimitiveVersion.status,
                    PrimitiveVersion.source,
                    PrimitiveVersion.parent_id,
                    PrimitiveVersion.checksum,
                )
                .join(Robot, Robot.id == PrimitiveVersion.robot_id)
                .order_by(Robot.name, PrimitiveVersion.version)
            )
            if args.robot:
                statement = statement.where(Robot.id == accounts.robot_by_name(session, args.robot).id)
            rows = session.execute(statement).all()
        _print(f"{'id':>5}  {'robot':<16} {'version':>7}  {'status':<10} {'source':<7} {'parent':>6}  checksum")
        _print(
            *(
                f"{r.id:>5}  {r.name:<16} {r.version:>7}  {r.status:<10} {r.source:<7} "
                f"{r.parent_id if r.parent_id is not None else '-':>6}  {r.checksum[:16]}"
                for r in rows
            )
        )
        _print(f"{len(rows)} version(s)")
        return EXIT_OK

    return _problem(run)


def cmd_primitives_publish(args: argparse.Namespace, settings: Settings) -> int:
    from server import versions
    from server.audit import CLI

    database = _database(settings)

    def run() -> int:
        with database.transaction() as session:
            version = versions.publish(session, args.version_id, actor=CLI, require_approval=False)
            _print(f"version {version.version} (id {version.id}) is published for robot {version.robot_id}")
        return EXIT_OK

    return _problem(run)


# --- the parser --------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="courtside-server",
        description="Courtside's server: recordings in, feedback kept, primitives versioned, refinement jobs. "
        "Settings come from COURTSIDE_* environment variables (docs/server.md).",
    )
    parser.add_argument("--version", action="version", version=f"courtside-server {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")

    serve = commands.add_parser("serve", help="run the HTTP server (and a worker thread)")
    serve.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    serve.add_argument("--migrate", action="store_true", help="upgrade the database schema first")
    serve.add_argument("--no-worker", action="store_true", help="do not run a worker inside the server")
    serve.set_defaults(handler=cmd_serve)

    worker = commands.add_parser("worker", help="run jobs (refinements and others) until stopped")
    worker.add_argument("--name", default="worker", help="name shown in job logs (the pid is appended)")
    worker.set_defaults(handler=cmd_worker)

    migrate = commands.add_parser("migrate", help="upgrade the database schema")
    migrate.add_argument("--revision", default="head", help="target revision (default head)")
    migrate.set_defaults(handler=cmd_migrate)

    users = commands.add_parser("users", help="manage users").add_subparsers(dest="action", metavar="ACTION")
    create = users.add_parser("create", help="create a user (asks for the password)")
    create.add_argument("username")
    create.add_argument("--role", choices=("evaluator", "operator", "admin"), default="evaluator")
    create.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    create.set_defaults(handler=cmd_users_create)
    users.add_parser("list", help="list users").set_defaults(handler=cmd_users_list)
    set_role = users.add_parser("set-role", help="change a user's role")
    set_role.add_argument("username")
    set_role.add_argument("role", choices=("evaluator", "operator", "admin"))
    set_role.set_defaults(handler=cmd_users_set_role)
    reactivate = users.add_parser("reactivate", help="make a deactivated user active again")
    reactivate.add_argument("username")
    reactivate.set_defaults(handler=cmd_users_reactivate)
    token = users.add_parser("token", help="issue an API token for a user (printed once)")
    token.add_argument("username")
    token.add_argument("--name", default="cli", help="label of the token")
    token.add_argument("--expires-hours", type=float, default=None, help="lifetime (default: no expiry)")
    token.set_defaults(handler=cmd_users_token)

    robots = commands.add_parser("robots", help="manage robots").add_subparsers(dest="action", metavar="ACTION")
    robot_create = robots.add_parser("create", help="create a robot")
    robot_create.add_argument("name")
    robot_create.add_argument("--urdf", help="URDF file (default: the bundled WAM on its wheelchair)")
    robot_create.set_defaults(handler=cmd_robots_create)
    robot_token = robots.add_parser("token", help="issue a token bound to a robot (printed once)")
    robot_token.add_argument("name")
    robot_token.add_argument("--name", dest="token_name", default="robot", help="label of the token")
    robot_token.set_defaults(handler=cmd_robots_token)

    primitives = commands.add_parser("primitives", help="manage primitive versions").add_subparsers(
        dest="action", metavar="ACTION"
    )
    imported = primitives.add_parser("import", help="store a StrokePrimitive JSON file as a version")
    imported.add_argument("file")
    imported.add_argument("--robot", required=True, help="the robot it is for")
    imported.add_argument("--publish", action="store_true", help="publish it if it passes the safety gate")
    imported.add_argument("--note", default=None)
    imported.set_defaults(handler=cmd_primitives_import)
    fit = primitives.add_parser("fit", help="fit a base primitive from a directory of demonstration bags, publish it")
    fit.add_argument("bag_dir")
    fit.add_argument("--robot", required=True, help="the robot it is for")
    fit.add_argument("--n-basis", type=int, default=10, help="basis functions per joint (default 10)")
    fit.add_argument("--max-iter", type=int, default=100, help="EM iteration cap (default 100)")
    fit.add_argument("--no-publish", action="store_true", help="store it as a candidate only")
    fit.set_defaults(handler=cmd_primitives_fit)
    listed = primitives.add_parser("list", help="list versions")
    listed.add_argument("--robot", default=None)
    listed.set_defaults(handler=cmd_primitives_list)
    publish = primitives.add_parser("publish", help="publish a version (it must pass the safety gate)")
    publish.add_argument("version_id", type=int)
    publish.set_defaults(handler=cmd_primitives_publish)
    add_demo_command(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        settings = getattr(args, "configure_settings", lambda _args: load_settings())(args)
    except ValidationError as exc:
        messages = "; ".join(str(error["msg"]).removeprefix("Value error, ") for error in exc.errors())
        sys.stderr.write(f"courtside-server: invalid settings: {messages}\n")
        return EXIT_USAGE
    try:
        return int(handler(args, settings))
    except CommandError as exc:
        sys.stderr.write(f"courtside-server: {exc}\n")
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
