"""Named values at the kernel boundary: every NamedTuple survives its record, field by field."""

from __future__ import annotations

from typing import NamedTuple, get_type_hints

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ik_service.numerics.records import dtype_of, empty_record, from_record, record
from ik_service.solver.kernel import KernelParams, SearchStats
from ik_service.solver.lm import LM, LM_RECORD, LMSchedule
from ik_service.solver.types import SolveOptions

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
ints = st.integers(-(2**62), 2**62)


def _values_for(cls: type) -> st.SearchStrategy:
    kinds = {float: finite, int: ints, bool: st.booleans()}
    hints = get_type_hints(cls)
    fields = [kinds[hints[name]] for name in cls._fields]  # type: ignore[attr-defined]
    return st.tuples(*fields).map(lambda t: cls(*t))


@pytest.mark.parametrize("cls", [KernelParams, SearchStats, LMSchedule])
@given(data=st.data())
def test_a_named_tuple_round_trips_through_its_record(cls: type, data: st.DataObject) -> None:
    value = data.draw(_values_for(cls))
    rec = record(value)
    assert rec.shape == (1,) and rec.dtype == dtype_of(cls)
    back = from_record(cls, rec)
    assert back == value
    assert [type(v) for v in back] == [type(v) for v in value]  # Python types, not numpy


def test_records_name_their_fields_and_the_schedule_is_the_one_used() -> None:
    assert dtype_of(KernelParams).names == KernelParams._fields
    assert from_record(LMSchedule, LM_RECORD) == LM
    opts = SolveOptions(max_iterations=77, position_weight=2.0)
    params = from_record(KernelParams, opts.kernel_record)
    assert params.max_iterations == 77 and params.position_weight == 2.0
    out = empty_record(SearchStats)
    assert from_record(SearchStats, out) == SearchStats(False, 0, 0, 0.0, 0.0, False, 0)


def test_a_field_of_another_type_is_refused() -> None:
    class Bad(NamedTuple):
        name: str

    with pytest.raises(TypeError, match="only float, int and bool"):
        dtype_of(Bad)
    assert np.dtype(dtype_of(LMSchedule)).isalignedstruct
