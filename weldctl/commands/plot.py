"""`weldctl plot FILE --out DIR`: the paper's figures from a telemetry file (msgpack or MCAP; lockstep or daemon)."""

from weldctl.errors import WeldctlError


def register(subparsers) -> None:
    parser = subparsers.add_parser("plot", help="plot a telemetry file (Figs. 11, 12, 16, 19, 20)")
    parser.add_argument("file", help="telemetry recording: msgpack stream or MCAP")
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.set_defaults(func=run)


def run(args) -> int:
    from weldctl.plotting import fig16_no_force_control, write_telemetry_plots
    from weldctl.runtime.mcap_log import read_any

    try:
        header, records = read_any(args.file)
    except OSError as exc:
        raise WeldctlError(f"{args.file}: {exc.strerror}") from exc
    if header.get("format") != "weldctl-telemetry":
        raise WeldctlError(f"{args.file}: not a weldctl telemetry stream")
    if not records:
        raise WeldctlError(f"{args.file}: no records")
    paths = write_telemetry_plots(records, args.out)
    mode = header.get("config", {}).get("cell", {}).get("control", {}).get("mode")
    if mode == "none":
        from pathlib import Path

        paths.append(fig16_no_force_control(records, Path(args.out)))
    for p in paths:
        print(p)
    return 0
