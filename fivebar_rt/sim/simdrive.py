"""`fivebar-rt simdrive`: the simulated drives as their own process.

    fivebar-rt simdrive --config config/fivebar.yaml [--bus INTERFACE:CHANNEL]

Runs one SimDriveSet (both drives, one plant) on any python-can bus until
SIGINT or SIGTERM, then exits 0. From the daemon config it reads `bus`,
`drive_profile` (relative to the config file) and `axes.motor2`/`axes.motor5`;
the plant comes from `fivebar_rt.sim.plant.make_plant(config_path)`. The
drives serve on the main thread; nothing else runs in the process.

Examples (a robot PC without drives, or two terminals on one machine):

    ip link add dev vcan0 type vcan && ip link set vcan0 up
    fivebar-rt simdrive --config config/fivebar.yaml --bus socketcan:vcan0
    fivebar-rt run --config config/fivebar.yaml --bus socketcan:vcan0

    python -m can_remote --interface virtual --channel fivebar --host 127.0.0.1 --port 54701
    fivebar-rt simdrive --config config/fivebar.yaml --bus remote:ws://127.0.0.1:54701/
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from fivebar_rt import console
from fivebar_rt.config import CONFIG_DIR, ConfigError, from_mapping, load_yaml
from fivebar_rt.fieldbus import AxisConfig, FieldbusError, load_profile, open_bus, override_bus


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(CONFIG_DIR / "fivebar.yaml"), metavar="FILE",
                        help="daemon config: bus, drive_profile, axes (default: %(default)s)")
    parser.add_argument("--bus", metavar="INTERFACE:CHANNEL",
                        help="override the config's bus, e.g. socketcan:vcan0 or remote:ws://127.0.0.1:54701/")
    parser.add_argument("--quiet", action="store_true", help="no start/stop lines on stderr")


def read_drive_side(config_path: str | Path, bus_override: str | None = None):
    """(bus kwargs, DriveProfile, (AxisConfig motor 2, AxisConfig motor 5)) from a daemon config."""
    from fivebar_rt.fieldbus.bus import check_bus_config

    path = Path(config_path)
    data = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(str(path), "(top level)", f"expected a mapping, got {data!r}")
    for key in ("bus", "drive_profile", "axes"):
        if key not in data:
            raise ConfigError(str(path), key, "missing key")
    bus = override_bus(data["bus"], bus_override) if bus_override else data["bus"]
    bus = check_bus_config(bus, str(path), "bus")
    if not isinstance(data["drive_profile"], str):
        raise ConfigError(str(path), "drive_profile", f"expected a path, got {data['drive_profile']!r}")
    profile = load_profile(path.parent / data["drive_profile"])
    axes_data = data["axes"]
    if not isinstance(axes_data, dict):
        raise ConfigError(str(path), "axes", f"expected a mapping with motor2 and motor5, got {axes_data!r}")
    axes = []
    for name in ("motor2", "motor5"):
        if name not in axes_data:
            raise ConfigError(str(path), f"axes.{name}", "missing key")
        axes.append(from_mapping(AxisConfig, axes_data[name], path, f"axes.{name}"))
    if axes[0].node_id == axes[1].node_id:
        raise ConfigError(str(path), "axes", f"motor2 and motor5 share node id {axes[0].node_id}")
    return bus, profile, tuple(axes)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM. ConfigError / FieldbusError propagate (the CLI prints them, exit 2)."""
    from fivebar_rt.sim.drives import SimDriveSet
    from fivebar_rt.sim.plant import make_plant  # lazily: the plant is another room

    bus_kwargs, profile, axes = read_drive_side(args.config, args.bus)
    plant = make_plant(args.config)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    bus = open_bus(bus_kwargs, str(args.config), "bus")
    try:
        sims = SimDriveSet(bus, profile, profile.eds_path, axes, plant)
        quiet = getattr(args, "quiet", False)
        if not quiet:
            console.err(f"simdrive: nodes {', '.join(str(a.node_id) for a in axes)} on {bus_kwargs['interface']}:"
                        f"{bus_kwargs['channel']} ({profile.name}); SIGINT/SIGTERM to stop")
        sims.serve_forever(stop)       # a closed stderr (`simdrive 2>&1 | head`) must not stop the drives
        if not quiet:
            console.err(f"simdrive: stopped after {sims.syncs} SYNCs")
    finally:
        bus.shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m fivebar_rt.sim.simdrive ...` (same as `fivebar-rt simdrive ...`)."""
    parser = argparse.ArgumentParser(prog="fivebar-rt simdrive", description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, FieldbusError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
