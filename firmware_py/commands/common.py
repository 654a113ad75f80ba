"""Argument helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from firmware_py.config import Config, load_config


def add_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None,
                   help="robot configuration (default: config/agro.toml of this checkout)")


def config_from(args: argparse.Namespace) -> Config:
    return load_config(args.config)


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


def print_json(obj: Any) -> None:
    """Exactly one JSON object on stdout (the acceptance checks read it)."""
    json.dump(obj, sys.stdout, allow_nan=False)
    sys.stdout.write("\n")
