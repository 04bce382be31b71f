"""Shared test fixtures. Reference data lives in tests/data/ (see tests/data/README.md)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


def load_data(name: str):
    """Load a (gzipped) JSON file from tests/data."""
    raw = (DATA / name).read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    return json.loads(raw)


@pytest.fixture(scope="session")
def traces() -> list:
    return load_data("traces_seed101.json.gz")
