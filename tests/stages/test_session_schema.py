"""The session schema keeps its own copies of the stages' registries (so that reading a session
file imports no numpy): they must name the same choices."""

from __future__ import annotations

from stages import session_schema
from stages.capture import SOURCES
from visemesh.geometry.scans import UNITS_M
from visemesh.speech.timeline import INTERPOLATIONS


def test_the_schema_offers_the_interpolations_the_timeline_has():
    assert set(session_schema.INTERPOLATIONS) == set(INTERPOLATIONS)


def test_the_schema_offers_the_units_scans_are_read_in():
    assert set(session_schema.UNITS) == set(UNITS_M)


def test_the_schema_offers_the_capture_sources():
    assert set(session_schema.SOURCES) == set(SOURCES)
