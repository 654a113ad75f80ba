"""Argument helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from typing import Any

from firmware_py.config import ARITHMETICS, Config
from firmware_py.validate import load_checked


def add_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="robot configuration (default: config/agro.toml of this checkout)")


def config_from(args: argparse.Namespace, build: bool = False) -> Config:
    """``--config`` loaded and checked as check-config checks it (:mod:`firmware_py.validate`: the
    schema, the bus budgets; the dry build of the law and drivers too when ``build``)."""
    return load_checked(args.config, build)


def add_arithmetic_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arithmetic", choices=ARITHMETICS, default=None,
                   help="float or fixed-point (integer) law (default: control.arithmetic of the config)")


def with_arithmetic(cfg: Config, args: argparse.Namespace) -> Config:
    """The config with ``--arithmetic`` applied (unchanged when the flag is absent)."""
    if getattr(args, "arithmetic", None) is None:
        return cfg
    return replace(cfg, control=replace(cfg.control, arithmetic=args.arithmetic))


def finite_float(text: str) -> float:
    """argparse type: a finite float (rejects 'nan', 'inf', '1e999')."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, found {text!r}")
    return v


def positive_float(text: str) -> float:
    v = finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, found {text!r}")
    return v


def json_safe(v: Any) -> Any:
    """``v`` with every non-finite float replaced by None (JSON null): NaN is not JSON."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    return v


def print_json(obj: Any) -> None:
    """Exactly one valid JSON object on stdout (non-finite numbers as null)."""
    json.dump(json_safe(obj), sys.stdout, allow_nan=False)
    sys.stdout.write("\n")
