"""Shared fixtures: the repository config and helpers to derive variants of it."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest

from firmware_py.config import Config, load_config, load_raw

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def cfg() -> Config:
    return load_config(REPO / "config" / "agro.toml")


@pytest.fixture()
def raw_cfg() -> dict[str, Any]:
    """A fresh deep copy of the TOML document, safe to mutate."""
    return copy.deepcopy(load_raw(REPO / "config" / "agro.toml"))
