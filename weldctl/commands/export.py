"""`weldctl export FILE --mcap OUT`: a msgpack telemetry recording converted to MCAP (Foxglove, PlotJuggler)."""

from weldctl.errors import WeldctlError
from weldctl.paths import DEFAULT_CELL


def register(subparsers) -> None:
    parser = subparsers.add_parser("export", help="convert a msgpack telemetry recording to MCAP")
    parser.add_argument("file", help="msgpack telemetry stream (`weldctl sim --record`, the daemon's `record`)")
    parser.add_argument("--mcap", required=True, metavar="OUT", help="the MCAP file to write")
    parser.add_argument("--config", default=str(DEFAULT_CELL),
                        help="cell file for the /tf frames when the recording's own URDF paths are gone "
                             "(default: %(default)s)")
    parser.add_argument("--no-tf", action="store_true", help="leave out /tf (no kinematics needed)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from weldctl.runtime.mcap_log import convert

    try:
        done = convert(args.file, args.mcap, None if args.no_tf else args.config, tf=not args.no_tf)
    except OSError as exc:
        raise WeldctlError(f"{exc.filename or args.file}: {exc.strerror or exc}") from exc
    print(f"{args.mcap}: {done['records']} cycles, {done['messages']} messages"
          + ("" if done["tf"] else " (no /tf)"))
    return 0
