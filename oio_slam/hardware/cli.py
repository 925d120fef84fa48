"""Parsing of command-line servo id lists (``--ids 1-6``, ``1,2,5``, ``0-252``)."""

from __future__ import annotations

from oio_slam.errors import ConfigError
from oio_slam.hardware.feetech import MAX_SERVO_ID


def parse_ids(text: str) -> tuple[int, ...]:
    """'1-6' / '1,2,5' / '0-252' -> ids in the order given, duplicates removed.

    Raises ConfigError on a malformed list, an id outside 0-252 or a reversed range ('7-3').
    """
    ids: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            bounds = [int(x) for x in part.split("-", 1)] if part else []
        except ValueError as e:
            raise ConfigError(f"--ids {text!r}: use e.g. 1-6 or 1,2,3") from e
        if len(bounds) == 2:
            lo, hi = bounds
            if lo > hi:
                raise ConfigError(f"--ids {text!r}: the range {part} is reversed; write {hi}-{lo}")
            ids.extend(range(lo, hi + 1))
        else:
            ids.extend(bounds)
    if not ids or any(not 0 <= i <= MAX_SERVO_ID for i in ids):
        raise ConfigError(f"--ids {text!r}: ids must be within 0-{MAX_SERVO_ID}")
    return tuple(dict.fromkeys(ids))
