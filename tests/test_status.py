"""The status idiom (jglocal.status): one ``describe`` per status type turns the int32 that a
jitted function returns into words, the same way in every layer."""

from __future__ import annotations

import numpy as np
import pytest

from jglocal.closed_loop import RunStatus
from jglocal.hlqr import DesignStatus
from jglocal.riccati import STATUS_HINT, CareStatus


@pytest.mark.parametrize("flags", [DesignStatus, RunStatus])
def test_flag_sets_describe_every_combination(flags):
    members = list(flags)
    assert [int(m) for m in members] == [2 ** k for k in range(len(members))]  # distinct bits
    assert flags.describe(0) == "OK"
    for mask in range(1, 2 ** len(members)):
        words = flags.describe(np.int32(mask)).split("+")  # numpy ints, as jit returns them
        assert words == [m.name for m in members if mask & m], mask


def test_run_status_names_match_what_experiments_record():
    assert RunStatus.describe(RunStatus.NONFINITE | RunStatus.STEP_TOO_LONG) == \
        "NONFINITE+STEP_TOO_LONG"


def test_care_status_describes_a_code_with_its_hint():
    assert CareStatus.describe(0) == "OK"
    for code in CareStatus:
        if code != CareStatus.OK:
            assert CareStatus.describe(np.int32(code)) == f"{code.name}: {STATUS_HINT[code]}"
    with pytest.raises(ValueError):
        CareStatus.describe(99)  # not a code: refused, not described
