"""Bus budget of one control cycle for the configured PDO layout.

How bits are counted (classic CAN 2.0A, 11-bit identifier, n data bytes):

    SOF 1 + identifier 11 + RTR 1 + IDE 1 + r0 1 + DLC 4 + data 8n
    + CRC 15 + CRC delimiter 1 + ACK slot 1 + ACK delimiter 1 + EOF 7
    + intermission 3                                   = 47 + 8n bits nominal

Bit stuffing inserts a complementary bit after five equal bits, in the part
from SOF to the end of the CRC sequence (34 + 8n bits). The worst case is
floor((34 + 8n - 1) / 4) stuff bits (Davis, Burns, Bril, Lukkien 2007, "CAN
schedulability analysis: refuted, revisited and revised", eq. for g = 34).
For 29-bit identifiers the frame is 67 + 8n bits and the stuffable part
54 + 8n.

One cycle = SYNC (0 bytes) + one RPDO and one TPDO per axis. With the
shipped layout (RPDO 4 bytes, TPDO 8 bytes, two axes) at 1 Mbit/s:
47 + 2·79 + 2·111 = 427 bits = 427 µs nominal, 55 + 2·95 + 2·135 = 515 µs
worst case (docs/canopen.md, Bus budget). Heartbeats (1 byte, 55 bits) are averaged in
separately from their periods.

Print it: `python -m fivebar_rt.fieldbus.budget [--profile P] [--rate HZ] [--bitrate B] [--axes N]`.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass


def frame_bits(data_bytes: int, extended: bool = False) -> tuple[int, int]:
    """(nominal bits, worst-case bits with stuffing) of one data frame."""
    if not 0 <= data_bytes <= 8:
        raise ValueError("a classic CAN frame carries 0..8 data bytes")
    base, stuffable = (67, 54) if extended else (47, 34)
    nominal = base + 8 * data_bytes
    worst = nominal + (stuffable + 8 * data_bytes - 1) // 4
    return nominal, worst


@dataclass(frozen=True)
class FrameLine:
    name: str
    data_bytes: int
    count: int
    nominal_bits: int      # per frame
    worst_bits: int        # per frame


@dataclass(frozen=True)
class Budget:
    lines: tuple[FrameLine, ...]
    bitrate: int
    rate_hz: float
    heartbeat_bits_per_s: tuple[float, float]   # nominal, worst (average)

    @property
    def frames(self) -> int:
        return sum(line.count for line in self.lines)

    @property
    def bits_nominal(self) -> int:
        return sum(line.count * line.nominal_bits for line in self.lines)

    @property
    def bits_worst(self) -> int:
        return sum(line.count * line.worst_bits for line in self.lines)

    @property
    def time_nominal_us(self) -> float:
        return self.bits_nominal / self.bitrate * 1e6

    @property
    def time_worst_us(self) -> float:
        return self.bits_worst / self.bitrate * 1e6

    @property
    def load_nominal(self) -> float:
        """Fraction of the bus time used at `rate_hz`, cyclic frames + heartbeats."""
        return (self.bits_nominal * self.rate_hz + self.heartbeat_bits_per_s[0]) / self.bitrate

    @property
    def load_worst(self) -> float:
        return (self.bits_worst * self.rate_hz + self.heartbeat_bits_per_s[1]) / self.bitrate

    @property
    def period_us(self) -> float:
        return 1e6 / self.rate_hz

    def report(self) -> str:
        out = [f"bus budget per cycle at {self.bitrate / 1e6:g} Mbit/s, {self.rate_hz:g} Hz "
               f"(classic CAN, 11-bit ids; bits = 47 + 8n, worst-case stuffing + floor((34 + 8n - 1)/4))",
               f"{'frame':<10}{'bytes':>6}{'count':>6}{'bits':>7}{'worst':>7}"]
        for line in self.lines:
            out.append(f"{line.name:<10}{line.data_bytes:>6}{line.count:>6}{line.nominal_bits:>7}{line.worst_bits:>7}")
        out.append(f"{'cycle':<10}{'':>6}{self.frames:>6}{self.bits_nominal:>7}{self.bits_worst:>7}")
        out.append(f"time on the bus per cycle: {self.time_nominal_us:.0f} µs nominal, "
                   f"{self.time_worst_us:.0f} µs worst case, of a {self.period_us:.0f} µs period")
        out.append(f"heartbeats (average): {self.heartbeat_bits_per_s[0] / 1e3:.1f} kbit/s nominal")
        out.append(f"bus load: {100 * self.load_nominal:.1f} % nominal, {100 * self.load_worst:.1f} % worst case")
        return "\n".join(out)


def cycle_budget(rpdo_bytes: int, tpdo_bytes: int, axes: int = 2, bitrate: int = 1_000_000,
                 rate_hz: float = 1000.0, heartbeat_periods_ms: tuple[float, ...] = ()) -> Budget:
    """Budget for SYNC + `axes` × (RPDO + TPDO) per cycle, plus heartbeats."""
    lines = []
    for name, n, count in (("SYNC", 0, 1), ("RPDO", rpdo_bytes, axes), ("TPDO", tpdo_bytes, axes)):
        nominal, worst = frame_bits(n)
        lines.append(FrameLine(name, n, count, nominal, worst))
    hb_nominal, hb_worst = frame_bits(1)
    per_s = sum(1000.0 / p for p in heartbeat_periods_ms if p > 0)
    return Budget(tuple(lines), bitrate, rate_hz, (per_s * hb_nominal, per_s * hb_worst))


def profile_budget(profile, axes: int = 2, bitrate: int = 1_000_000, rate_hz: float = 1000.0) -> Budget:
    """Budget of a DriveProfile's PDO layout, with its heartbeat periods."""
    hb = profile.heartbeat
    periods = (hb.master_producer_ms,) + (hb.drive_producer_ms,) * axes
    return cycle_budget(profile.rpdo_layout.size, profile.tpdo_layout.size, axes, bitrate, rate_hz, periods)


def main(argv: list[str] | None = None) -> int:
    from fivebar_rt.config import DRIVERS_DIR, ConfigError

    from .profile import load_profile

    parser = argparse.ArgumentParser(prog="python -m fivebar_rt.fieldbus.budget", description=__doc__.split("\n")[0])
    parser.add_argument("--profile", default=str(DRIVERS_DIR / "delta_asda/profile.yaml"))
    parser.add_argument("--rate", type=float, default=1000.0, help="cycle rate (Hz)")
    parser.add_argument("--bitrate", type=int, default=1_000_000, help="bit/s")
    parser.add_argument("--axes", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        profile = load_profile(args.profile)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"profile: {args.profile}: RPDO {list(profile.rpdo_layout.entries)} = {profile.rpdo_layout.size} bytes, "
          f"TPDO {list(profile.tpdo_layout.entries)} = {profile.tpdo_layout.size} bytes")
    print(profile_budget(profile, args.axes, args.bitrate, args.rate).report())
    return 0


if __name__ == "__main__":
    sys.exit(main())
