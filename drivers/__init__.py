"""Hardware adapters, chosen by name from the configuration through lazy imports (as python-can does)."""

from __future__ import annotations

import importlib

from weldctl.errors import ConfigError

# transport name -> "module:class"; a simulator is just another backend behind the same interface.
SERVO_BACKENDS = {
    "canopen": "weldctl.drivers.canopen:CanopenServoGroup",
    "ethercat": "weldctl.drivers.ethercat:EthercatServoGroup",
}
SENSOR_BACKENDS = {
    "optoforce": "weldctl.drivers.optoforce:OptoForceSensor",
}


def _load(table: dict, name: str, what: str):
    try:
        module, cls = table[name].split(":")
    except KeyError:
        raise ConfigError(f"unknown {what} driver {name!r} (known: {', '.join(sorted(table))})") from None
    return getattr(importlib.import_module(module), cls)


def make_servo_group(cell, robot):
    """The servo group of one robot on its configured bus."""
    bus = next(b for b in cell.buses if b.name == robot.drive.bus)
    cls = _load(SERVO_BACKENDS, bus.transport, "servo")
    if bus.transport == "canopen":
        group = cls(bus.channel, bus.interface, robot.drive.node_ids, robot.drive.counts_per_rad,
                    period_s=cell.scheduler.period_s, bitrate=bus.bitrate, host=bus.host, port=bus.port,
                    axis_names=[f"{robot.name}.j{j + 1}" for j in range(len(robot.drive.node_ids))],
                    load_limit=bus.max_load_fraction)
    else:
        group = cls(bus.channel, robot.drive.node_ids, robot.drive.counts_per_rad, period_s=cell.scheduler.period_s)
    # The bus's command-to-feedback latency, for the following-error monitor (in-process groups: 1 cycle).
    group.feedback_delay_cycles = bus.feedback_delay_cycles
    return group


def make_sensor(cell, sensor):
    cls = _load(SENSOR_BACKENDS, sensor.driver, "sensor")
    return cls(sensor.address, sensor.port, counts_per_n=sensor.counts_per_n, counts_per_nm=sensor.counts_per_nm,
               rate_hz=sensor.rate_hz, filter_code=sensor.filter_code)
