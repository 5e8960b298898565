"""`weldctl ui`: the operator's web screen, a separate process that talks to the daemon only through its socket."""

import sys

from weldctl.paths import DEFAULT_CELL

DEFAULT_PORT = 8765


def register(subparsers) -> None:
    p = subparsers.add_parser("ui", help="web screen for the operator: live state, plots, 3D cell, commands")
    p.add_argument("--socket", help="daemon socket (default: from the config)")
    p.add_argument("--config", default=str(DEFAULT_CELL), help="cell file: kinematics for the 3D view, "
                   "poses for calibrate (default: %(default)s)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default %(default)s; any other "
                   "needs --token-file)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port (default %(default)s; 0 = any free)")
    p.add_argument("--token-file", help="the commands' token, kept here (mode 0600; made on first use); "
                   "without it a new token is made for this run and printed in the page's address")
    p.add_argument("--poll-hz", type=float, default=20.0, help="status polls (and pushes) per second, 10 to 50")
    p.add_argument("--calibration-out", default="gravity.json", help="where calibrate writes the fitted file")
    p.set_defaults(func=run)


def run(args) -> int:
    import asyncio
    import logging
    import secrets

    from weldctl.commands.ctl import _socket
    from weldctl.config import load_cell
    from weldctl.errors import ConfigError
    from weldctl.ui.server import UiServer, is_loopback, load_or_create_token, serve

    if not is_loopback(args.host) and not args.token_file:
        print(f"weldctl ui: --host {args.host} is reachable from other machines; refusing to start without "
              "--token-file (the token that commands need, kept with mode 0600)", file=sys.stderr)
        return 2
    if not 10.0 <= args.poll_hz <= 50.0:
        raise ConfigError(f"--poll-hz = {args.poll_hz} must be in [10, 50]")
    token = load_or_create_token(args.token_file) if args.token_file else secrets.token_urlsafe(32)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(message)s")
    cell = load_cell(args.config)
    server = UiServer(args.socket or _socket(args), token, cell, poll_period_s=1.0 / args.poll_hz,
                      calibration_out=args.calibration_out)

    def ready(url: str) -> None:
        where = f"token in {args.token_file}" if args.token_file else f"commands: {url}#token={token}"
        print(f"weldctl ui ready: {url} ({where})", flush=True)

    try:
        asyncio.run(serve(server, args.host, args.port, ready))
    except OSError as exc:
        print(f"weldctl ui: cannot listen on {args.host}:{args.port}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 0
