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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked ``socketcan`` skip (or fail, under AGRO_REQUIRE_SOCKETCAN=1) without vcan0/vcan1."""
    from tests import socketcan_env

    marked = [item for item in items if item.get_closest_marker("socketcan")]
    why = socketcan_env.missing() if marked else ""
    if not why:
        return
    if socketcan_env.required():
        raise pytest.UsageError(f"AGRO_REQUIRE_SOCKETCAN=1 but SocketCAN is not usable here: {why}")
    mark = pytest.mark.skip(reason=socketcan_env.skip_reason(why))
    for item in marked:
        item.add_marker(mark)
