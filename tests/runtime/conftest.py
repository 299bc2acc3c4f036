"""Fixtures of the runtime's tests."""

from __future__ import annotations

import os

import pytest


@pytest.fixture
def syncs(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count fsyncs instead of waiting for the disk (the outbox and session log tests, every one).

    What the unit tests check does not depend on the disk's cache; the kill -9 tests run their
    children with the real fsync all the same.
    """
    calls: list[int] = []
    monkeypatch.setattr(os, "fsync", calls.append)
    return calls
