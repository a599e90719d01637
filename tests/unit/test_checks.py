"""The one settings-field check (vehicles.checks.check_numbers): what passes, what is refused, and how it says so."""

import math
from dataclasses import dataclass

import numpy as np
import pytest

from vehicles.checks import check_numbers, is_real


@dataclass(frozen=True)
class Knobs:
    gain: float = 1.0
    count: int = 3
    limit: float = math.inf


def test_is_real():
    assert is_real(1) and is_real(2.5) and is_real(np.float64(3.0))
    assert not is_real(True) and not is_real(math.nan) and not is_real(math.inf) and not is_real("1")


def test_good_fields_pass():
    k = Knobs()
    check_numbers(k, "gain", above=0.0, at_most=10.0)
    check_numbers(k, "count", integer=True, at_least=1)
    check_numbers(k, "limit", above=0.0, allow_inf=True)


@pytest.mark.parametrize("knobs, kw, message", [
    (Knobs(gain=0.0), {"above": 0.0}, r"Knobs.gain must be a finite number > 0, got 0.0"),
    (Knobs(gain=math.nan), {}, r"Knobs.gain must be a finite number, got nan"),
    (Knobs(gain=True), {}, r"Knobs.gain must be a finite number, got True"),
    (Knobs(gain=11.0), {"at_least": 0.0, "at_most": 10.0}, r"must be a finite number >= 0 and <= 10, got 11.0"),
    (Knobs(count=2.0),  # type: ignore[arg-type]
     {"integer": True}, r"Knobs.count must be an integer, got 2.0"),
    (Knobs(count=0), {"integer": True, "at_least": 1}, r"Knobs.count must be an integer >= 1, got 0"),
])
def test_bad_fields_name_the_field_and_the_rule(knobs, kw, message):
    name = "count" if "count" in message else "gain"
    with pytest.raises(ValueError, match=message):
        check_numbers(knobs, name, **kw)


def test_inf_only_where_allowed():
    with pytest.raises(ValueError, match="finite number"):
        check_numbers(Knobs(), "limit")
    with pytest.raises(ValueError, match=r"number \(or inf\)"):
        check_numbers(Knobs(limit=-math.inf), "limit", allow_inf=True)
