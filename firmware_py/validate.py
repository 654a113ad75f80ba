"""What ``agro check-config`` refuses, and so what ``agro run`` and the simulators refuse too.

Three layers, one function each, every caller going through :func:`refusals`:

1. the schema and the cross-key rules (:func:`firmware_py.config.parse_config`: one key's type
   and range, rules between keys) — a :class:`ConfigError` when the file loads;
2. the bus budgets and limits the drivers cannot honour (:func:`drivers.busload.check`);
3. a dry build of what ``agro run`` builds (:func:`build_errors`: the law in its arithmetic, the
   drivers on :class:`UnopenedBus` stand-ins, IMU, allocator, limits, state machine).

``agro check-config`` and ``agro run`` apply all three and print the same line
(:func:`refusal`); ``agro sim``, ``agro hil``, ``agro hil serve`` and ``agro bench`` apply 1 and 2
(they build the law and drivers themselves right after); ``agro replay --rerun`` applies 1 and 2
to the config a flight recorded.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import can

from drivers import busload
from firmware_py.config import Config, load_config
from firmware_py.errors import AgroError, BusError, ConfigError


class UnopenedBus(can.BusABC):
    """Stands in for a configured bus while the drivers are built; it is never opened and refuses
    every frame, so building a driver on it proves the config without touching the wire."""

    def __init__(self, name: str) -> None:
        super().__init__(channel=name)
        self.channel_info = f"unopened {name}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise BusError(f"bus {self.channel_info!r} is not opened (check-config)")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def build_errors(cfg: Config) -> list[str]:
    """Build what ``agro run`` builds (law, drivers on :class:`UnopenedBus`, IMU, allocator,
    limits, state machine); one line per refusal (empty: ``agro run`` accepts this config)."""
    from firmware_py.assembly import build_firmware
    from firmware_py.clock import MonotonicClock
    from firmware_py.control import make_law

    try:
        law = make_law(cfg.control.law, cfg)
    except (AgroError, ValueError) as exc:
        return [f"control.law = {cfg.control.law!r} (arithmetic {cfg.control.arithmetic!r}): {exc}"]
    buses = {b.name: UnopenedBus(b.name) for b in cfg.can.buses}
    try:
        fw = build_firmware(cfg, MonotonicClock(cfg.loop.spin_us), buses=buses, law=law,
                            telemetry_thread=False)
        del fw
    except (AgroError, ValueError) as exc:
        return [f"agro run would refuse this config: {exc}"]
    finally:
        for b in buses.values():
            b.shutdown()
    return []


def refusals(cfg: Config, build: bool = True) -> list[str]:
    """One line per reason ``agro run`` refuses ``cfg`` beyond the schema (layers 2 and 3)."""
    return (build_errors(cfg) if build else []) + busload.check(cfg)


def refusal(cfg: Config, errors: Sequence[str]) -> ConfigError:
    """The one error line check-config and run print for ``errors``."""
    return ConfigError(f"{cfg.source}: " + "; ".join(errors))


def checked(cfg: Config, build: bool = True) -> Config:
    """``cfg`` when nothing refuses it, else the :func:`refusal`."""
    errors = refusals(cfg, build)
    if errors:
        raise refusal(cfg, errors)
    return cfg


def load_checked(path: str | Path | None, build: bool = True) -> Config:
    """:func:`load_config` (layer 1), then :func:`checked` (layers 2 and 3 when ``build``)."""
    return checked(load_config(path), build)
