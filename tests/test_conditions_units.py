"""``Conditions`` <-> ``captures.csv`` row: the measurement format's units are us and ns.

``integration_time_us = integration_time_s * 1e6`` and ``delay_ns = delay_s * 1e9``, both ways
(docs/measurement-format.md). The docstring examples use a zero delay, where a wrong factor for
the delay does not show; simulated sets with a delay sweep write these columns.
"""

from __future__ import annotations

import pytest

from tofeval.conditions import Conditions


def test_to_row_writes_microseconds_and_nanoseconds():
    c = Conditions(distance_m=1.2, integration_time_s=3.5e-4, delay_s=2.5e-9)
    row = c.to_row()
    assert row["integration_time_us"] == pytest.approx(350.0, rel=1e-12)
    assert row["delay_ns"] == pytest.approx(2.5, rel=1e-12)


def test_from_row_reads_microseconds_and_nanoseconds_and_round_trips():
    c = Conditions.from_row({"distance_m": 0.8, "integration_time_us": 250.0, "delay_ns": 7.5})
    assert c.integration_time_s == pytest.approx(250e-6, rel=1e-12)
    assert c.delay_s == pytest.approx(7.5e-9, rel=1e-12)
    back = Conditions.from_row(c.to_row())
    assert back.integration_time_s == pytest.approx(c.integration_time_s, rel=1e-12)
    assert back.delay_s == pytest.approx(c.delay_s, rel=1e-12)
