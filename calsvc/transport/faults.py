"""Fault knobs every emulator offers: what a real link does to replies, switchable while it runs."""

from __future__ import annotations

import random
import time
from collections import Counter
from collections.abc import Callable


def flip_one_byte(data: bytes, rng: random.Random, lo: int = 0, hi: int | None = None,
                  avoid: bytes = b"") -> bytes:
    """``data`` with one byte in ``data[lo:hi]`` changed to another printable ASCII byte, never one
    of ``avoid`` (a protocol's delimiters, so the damage stays inside one frame)."""
    hi = len(data) if hi is None else hi
    if hi <= lo:
        return data
    out = bytearray(data)
    i = rng.randrange(lo, hi)
    out[i] = rng.choice([c for c in range(0x20, 0x7F) if c != out[i] and c not in avoid])
    return bytes(out)


class FaultKnobs:
    """``corrupt_rate``, ``drop_rate``, ``silent``, ``delay`` and the ``stats`` counters proving them.

    An emulator calls :meth:`faulted` on every reply it is about to send and sends what comes back
    (nothing for None). Tests change the attributes while the emulator runs. ``stats`` counts
    ``replies`` (sent), ``dropped``, ``corrupted`` and ``silenced``, plus whatever the emulator adds
    (``requests``, ``connections``, ...).
    """

    corrupt_rate: float
    drop_rate: float
    silent: bool
    delay: float

    def init_faults(self, *, corrupt_rate: float = 0.0, drop_rate: float = 0.0, silent: bool = False,
                    delay: float = 0.0, seed: int | None = None) -> None:
        for name, value in (("corrupt_rate", corrupt_rate), ("drop_rate", drop_rate)):
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], not {value!r}")
        if float(delay) < 0:
            raise ValueError(f"delay must be >= 0 seconds, not {delay!r}")
        self.corrupt_rate, self.drop_rate = float(corrupt_rate), float(drop_rate)
        self.silent, self.delay = bool(silent), float(delay)
        self.rng = random.Random(seed)
        self.stats: Counter[str] = Counter()

    def corrupt(self, data: bytes) -> bytes:
        """How a corrupted reply looks (override to keep the damage detectable by the protocol)."""
        return flip_one_byte(data, self.rng, 0, max(len(data) - 1, 0))

    def lost(self) -> bool:
        """True when this request or reply is lost: the device is ``silent``, or ``drop_rate`` struck."""
        if self.silent:
            self.stats["silenced"] += 1
            return True
        if self.drop_rate and self.rng.random() < self.drop_rate:
            self.stats["dropped"] += 1
            return True
        return False

    def damaged(self, data: bytes, corrupt: Callable[[bytes], bytes] | None = None) -> bytes:
        """``data`` as it goes out: corrupted at ``corrupt_rate``, after ``delay`` seconds."""
        if self.corrupt_rate and self.rng.random() < self.corrupt_rate:
            data = (corrupt or self.corrupt)(data)
            self.stats["corrupted"] += 1
        if self.delay:
            time.sleep(self.delay)
        self.stats["replies"] += 1
        return data

    def faulted(self, data: bytes, corrupt: Callable[[bytes], bytes] | None = None) -> bytes | None:
        """The bytes to send for a reply after the fault knobs (None: send nothing); sleeps ``delay``."""
        return None if self.lost() else self.damaged(data, corrupt)
