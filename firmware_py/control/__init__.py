"""Attitude control laws and the registry that builds them from the config.

``make_law(name, cfg)`` is the one place a law is chosen; the CLI's ``--controller``
choices come from :data:`LAW_FACTORIES`.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_py.config import Config
from firmware_py.control.backstepping import AdaptiveBacksteppingLaw, BacksteppingLaw
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.control.fixed import make_fixed_law
from firmware_py.control.fixed_mintime import FixedMintimeLaw
from firmware_py.control.fixed_smooth import FixedSmoothBacksteppingLaw
from firmware_py.control.mintime import MintimeLaw
from firmware_py.control.pd import FeedbackLinearizedPDLaw, PDLaw
from firmware_py.control.smooth import SmoothBacksteppingLaw
from firmware_py.errors import ConfigError

LawFactory = Callable[[Config], AttitudeLaw]

LAW_FACTORIES: dict[str, LawFactory] = {
    "pd": lambda cfg: PDLaw(cfg.control.pd),
    "fl": lambda cfg: FeedbackLinearizedPDLaw(cfg.control.pd),
    "bs": lambda cfg: BacksteppingLaw(cfg.control.bs, cfg.control.period_s),
    "abs": lambda cfg: AdaptiveBacksteppingLaw(cfg.control.abs, cfg.control.period_s),
    "mintime": lambda cfg: MintimeLaw(cfg.control.mintime, cfg.robot, cfg.control.period_s, cfg.control.sbs,
                                      cfg.control.body_box, cfg.control.momentum),
    "sbs": lambda cfg: SmoothBacksteppingLaw(cfg.control.sbs, cfg.robot, cfg.control.body_box,
                                              cfg.control.momentum),
}


def make_law(name: str, cfg: Config) -> AttitudeLaw:
    """Build the named law with the config's gains and control period."""
    try:
        factory = LAW_FACTORIES[name]
    except KeyError:
        known = ", ".join(LAW_FACTORIES)
        raise ConfigError(f"control law: expected one of {known}, found {name!r}") from None
    if cfg.control.arithmetic == "fixed":
        if name == "sbs":
            return FixedSmoothBacksteppingLaw(cfg.control.sbs, cfg.robot, cfg.control.body_box,
                                              cfg.control.momentum)
        if name == "mintime":
            return FixedMintimeLaw(cfg.control.mintime, cfg.robot, cfg.control.period_s, cfg.control.sbs,
                                   cfg.control.body_box, cfg.control.momentum)
        return make_fixed_law(name, cfg)
    return factory(cfg)


__all__ = ["LAW_FACTORIES", "AttitudeLaw", "LawState", "Reference", "make_law"]
