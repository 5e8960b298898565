"""The one exception tree of weldctl; drivers convert their causes into it with `raise ... from`."""


class WeldctlError(Exception):
    """Base of every error weldctl raises on purpose."""


class ConfigError(WeldctlError):
    """A configuration file, key or value is wrong; the message names file, key path, value and limit."""


class DriverError(WeldctlError):
    """A hardware adapter or emulator failed to open, configure or talk to its device."""


class PlanningError(WeldctlError):
    """No feasible plan: unreachable pose, joint limit, branch switch or collision."""
