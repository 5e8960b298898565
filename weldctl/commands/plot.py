"""`weldctl plot FILE --out DIR`: the paper's figures from a telemetry file (msgpack or MCAP; lockstep or daemon)."""

from weldctl.errors import WeldctlError

# Each figure and the record fields it needs: name -> (ndim, least width of the last axis). A daemon's
# recording has no plan or plant truth per record, so only the figures its fields allow are drawn.
FIGURES = {
    "fig11": {"t": (1, 0), "obj_pos_plan": (2, 3), "obj_pos_actual": (2, 3)},
    "fig12": {"t": (1, 0), "h_int_des": (2, 3), "h_int": (2, 3)},
    "fig19_20": {"t": (1, 0), "tcp_pos_actual": (3, 3), "tcp_pos_plan": (3, 3), "torch_err_m": (1, 0)},
}
NO_CONTROL_FIGURE = {"t": (1, 0), "h_int_true": (2, 6)}


def register(subparsers) -> None:
    parser = subparsers.add_parser("plot", help="plot a telemetry file (Figs. 11, 12, 16, 19, 20)")
    parser.add_argument("file", help="telemetry recording: msgpack stream or MCAP")
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.set_defaults(func=run)


def check_fields(records: list, fields: dict, name: str) -> bool:
    """True when every record holds every field as numbers of the shape asked; False when a field is absent
    from some record (the figure is skipped); WeldctlError naming the file and field when one is malformed."""
    import numpy as np

    if not all(isinstance(r, dict) and k in r for r in records for k in fields):
        return False
    for key, (ndim, width) in fields.items():
        try:
            a = np.asarray([r[key] for r in records], dtype=float)
        except (TypeError, ValueError, OverflowError):
            raise WeldctlError(f"{name}: telemetry field {key!r} is not numbers of one shape in every record") \
                from None
        if a.ndim != ndim or (width and a.shape[-1] < width) or (ndim == 3 and a.shape[1] < 3):
            raise WeldctlError(f"{name}: telemetry field {key!r} has shape {a.shape[1:]} per record, "
                               f"{ndim - 1} axes of at least {width} expected")
    return True


def run(args) -> int:
    import sys
    from pathlib import Path

    from weldctl.plotting import fig11_object, fig12_internal, fig16_no_force_control, fig19_20_deviation
    from weldctl.runtime.mcap_log import read_any
    from weldctl.runtime.telemetry import TelemetryReader

    trailing = 0
    try:
        if str(args.file).endswith(".mcap"):
            header, records = read_any(args.file)
        else:
            with TelemetryReader(args.file) as reader:
                header, records = reader.header, list(reader)
                trailing = reader.trailing_bytes
    except OSError as exc:
        raise WeldctlError(f"{args.file}: {exc.strerror or exc}") from exc
    if not records:
        raise WeldctlError(f"{args.file}: no records")
    if trailing:  # a recording cut short (the daemon killed): plot what is complete
        print(f"weldctl plot: {args.file}: the last {trailing} bytes are a partial record, ignored", file=sys.stderr)
    draw = {"fig11": fig11_object, "fig12": fig12_internal, "fig19_20": fig19_20_deviation}
    out = Path(args.out)
    paths = []
    for fig, fields in FIGURES.items():
        if check_fields(records, fields, args.file):
            out.mkdir(parents=True, exist_ok=True)
            made = draw[fig](records, out)
            paths.extend(made if isinstance(made, list) else [made])
    config = header.get("config")
    cell = config.get("cell") if isinstance(config, dict) else None
    control = cell.get("control") if isinstance(cell, dict) else None
    if isinstance(control, dict) and control.get("mode") == "none" and check_fields(records, NO_CONTROL_FIGURE,
                                                                                    args.file):
        paths.append(fig16_no_force_control(records, out))
    if not paths:
        raise WeldctlError(f"{args.file}: its records hold none of the fields a figure needs "
                           f"(e.g. {', '.join(FIGURES['fig12'])})")
    for p in paths:
        print(p)
    return 0
