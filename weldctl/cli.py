"""The `weldctl` command line: discovers every subcommand module in weldctl.commands."""

import argparse
import importlib
import pkgutil
import sys

from weldctl import __version__, commands
from weldctl.errors import ConfigError, WeldctlError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="weldctl", description=__doc__)
    parser.add_argument("--version", action="version", version=f"weldctl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # Each module in weldctl/commands registers its own subcommand, so adding one touches no shared file.
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"weldctl.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # a process of its own (not main() called by a test): die with the `weldctl` that started it
        from weldctl.runtime.child import die_with_parent

        die_with_parent()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"weldctl: configuration error: {exc}", file=sys.stderr)
        return 2
    except WeldctlError as exc:
        print(f"weldctl: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
