"""`oio-slam hw scan --port URL`: list the servos on a Feetech bus.

The lead wires it in: ``from oio_slam.hardware import cli as hw_cli; hw_cli.add_parser(sub)``
and, for ``args.command == "hw"``, ``return hw_cli.run(args)``.
"""

from __future__ import annotations

import argparse
import sys
from typing import TextIO

from oio_slam.errors import ConfigError, DeviceError
from oio_slam.hardware.feetech import DEFAULT_BAUDRATE, MAX_SERVO_ID, STS3215_MODEL


def parse_ids(text: str) -> tuple[int, ...]:
    """'1-6' / '1,2,5' / '0-252' -> ids. Raises ConfigError."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                ids.extend(range(lo, hi + 1))
            elif part:
                ids.append(int(part))
    except ValueError as e:
        raise ConfigError(f"--ids {text!r}: use e.g. 1-6 or 1,2,3") from e
    if not ids or any(not 0 <= i <= MAX_SERVO_ID for i in ids):
        raise ConfigError(f"--ids {text!r}: ids must be within 0-{MAX_SERVO_ID}")
    return tuple(dict.fromkeys(ids))


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add `hw` (with `scan`) to an argparse subparsers object; returns the `hw` parser."""
    hw = subparsers.add_parser("hw", help="hardware tools (Feetech servo bus)")
    sub = hw.add_subparsers(dest="hw_command", required=True)
    scan = sub.add_parser("scan", help="list servos on a Feetech bus (id, model, position)")
    scan.add_argument("--port", required=True,
                      help="port URL, e.g. serial:///dev/ttyACM0, /dev/serial/by-id/..., oiosim://so101")
    scan.add_argument("--baud", type=int, default=DEFAULT_BAUDRATE, help="bus speed (default 1000000)")
    scan.add_argument("--ids", default="0-252", help="ids to ping, e.g. 1-6 (default 0-252)")
    scan.add_argument("--timeout-s", type=float, default=0.02, help="reply timeout per id [s]")
    return hw


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run `hw scan`; 0 when servos were found, 1 on a device error or none found, 2 on bad usage."""
    from oio_slam.hardware.bus import scan

    out = out or sys.stdout
    err = err or sys.stderr
    try:
        ids = parse_ids(args.ids)
        found = scan(args.port, ids=ids, baud=args.baud, timeout_s=args.timeout_s)
    except ConfigError as e:
        print(f"oio-slam hw scan: {e}", file=err)
        return 2
    except DeviceError as e:
        print(f"oio-slam hw scan: {e}", file=err)
        return 1
    if not found:
        print(f"oio-slam hw scan: no servo answered on {args.port} at {args.baud} baud: check "
              "power, wiring and the baud rate", file=err)
        return 1
    print(f"{'id':>3}  {'model':<14}  {'position':>8}  status", file=out)
    for s in found:
        model = f"{s.model}" + (" (STS3215)" if s.model == STS3215_MODEL else "")
        print(f"{s.servo_id:>3}  {model:<14}  {s.position:>8}  0x{s.error:02X}", file=out)
    return 0
