"""The status idiom every layer uses: inside ``jit`` a function returns an ``int32`` status
(0 = OK) instead of raising or returning NaN; outside, one ``describe`` turns it into words.

* a single outcome (one code at a time) is an :class:`enum.IntEnum`:
  :class:`jglocal.riccati.CareStatus`;
* a set of independent conditions is a :class:`StatusFlags` (an :class:`enum.IntFlag`):
  :class:`jglocal.hlqr.DesignStatus` (a design) and :class:`jglocal.closed_loop.RunStatus`
  (a vehicle run).

``Flags.describe(status)`` gives ``"OK"`` or the names of the raised flags joined by ``+``
(``"NONFINITE+STEP_TOO_LONG"``); each member's docstring-comment in its class says what it
means.
"""

from __future__ import annotations

import enum

__all__ = ["StatusFlags"]


class StatusFlags(enum.IntFlag):
    """Base of the bit-set status types (no members of its own)."""

    @classmethod
    def describe(cls, status) -> str:
        """``"OK"`` for 0, else the raised flags' names joined by ``+``."""
        value = int(status)
        names = [member.name for member in cls if value & member]
        return "+".join(names) if names else "OK"
