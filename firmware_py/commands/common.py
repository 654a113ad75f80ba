"""Argument helpers shared by the subcommands."""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from firmware_py.config import ARITHMETICS, Config
from firmware_py.validate import load_checked


def add_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default=None, type=input_file,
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


def port_number(text: str) -> int:
    """argparse type: a TCP/UDP port, 1 … 65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 1 … 65535, found {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 1 … 65535, found {text!r}")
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


# ------------------------------------------------- bounded flags and paths ---
SEED_MAX = 2**32 - 1            # numpy's SeedSequence takes any non-negative int; 32 bits is plenty
RUN_DURATION_MAX_S = 366 * 86400.0   # threading.Timer overflows near 1e10 s; a year is enough
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def seed_arg(text: str) -> int:
    """argparse type: a seed in [0, 2**32 - 1] (numpy refuses negative seeds)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, {SEED_MAX}], found {text!r}") from None
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"expected an integer in [0, {SEED_MAX}], found {text!r}")
    return v


def run_duration(text: str) -> float:
    """argparse type: ``agro run --duration`` in (0, one year] seconds."""
    v = positive_float(text)
    if v > RUN_DURATION_MAX_S:
        raise argparse.ArgumentTypeError(f"expected a number in (0, {RUN_DURATION_MAX_S:g}] s, "
                                         f"found {text!r}")
    return v


def _kind(p: Path) -> str:
    """'' for a regular file (or nothing there), else what it is."""
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        return ""
    except OSError as exc:
        return f"not accessible ({exc.strerror or exc})"
    if stat.S_ISREG(mode):
        return ""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (reading or writing it would block)"
    return "not a regular file"


def input_file(text: str) -> str:
    """argparse type: an existing regular file (a FIFO would block the read forever)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a file name, found ''")
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    what = _kind(p)
    if what:
        raise argparse.ArgumentTypeError(f"{text}: expected a regular file, found {what}")
    return text


def output_file(text: str, suffixes: tuple[str, ...] = ()) -> str:
    """An output file that can be written where it is named: a regular file or nothing yet, in an
    existing writable directory, ending in one of ``suffixes`` (when given)."""
    if not text:
        raise argparse.ArgumentTypeError("expected a file name, found ''")
    p = Path(text)
    if suffixes and p.suffix.lower() not in suffixes:
        raise argparse.ArgumentTypeError(f"{text}: expected a file name ending in {', '.join(suffixes)}")
    what = _kind(p)
    if what:
        raise argparse.ArgumentTypeError(f"{text}: expected a regular file to write, found {what}")
    parent = p.parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text}: directory {str(parent)!r} is not writable")
    return text


def plot_file(text: str) -> str:
    """argparse type: ``--plot FILE`` ending in .png, .pdf or .svg (matplotlib writes what it says)."""
    return output_file(text, PLOT_SUFFIXES)


def any_output_file(text: str) -> str:
    """argparse type: an output file of any name (``--export-config``)."""
    return output_file(text)
