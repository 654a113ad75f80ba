"""The rest certificate over an existing campaign, without re-flying the firmware.

``python -m hil.campaigns.rest_study DIR --out FILE.csv [--workers 2] [--config FILE]`` re-draws
the throws of the campaign in DIR (its ``campaign.json``: throw i is a pure function of (config,
spec, i)), runs only :func:`hil.campaigns.campaign.rest_certificate` for each throw index of
``DIR/throws.csv`` and appends one row per throw to FILE (``throw`` + the rest columns, fsync'd; a
rerun skips the indices already there). Then it joins the verdicts with the campaign's rows (the
firmware's ``success`` and ``momentum_ratio`` are already there) and prints: how many throws are
rest-certified, the firmware's success over them, and the losses by momentum_ratio bin.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from firmware_py.config import Config, load_config
from hil.campaigns.campaign import (
    REST_COLUMNS,
    SPEC_FILE,
    CampaignError,
    CampaignSpec,
    _die_with_parent,
    fork_pool_map,
    format_cell,
    read_rows,
    rest_certificate,
)
from hil.campaigns.realistic import RealThrow

MOMENTUM_BINS = (0.0, 0.5, 0.7, 0.85, 1.0, 1.1, float("inf"))
_OUT_COLUMNS = ("throw", *REST_COLUMNS)
_W: dict[str, Any] = {}


def _init(cfg: Config, spec: CampaignSpec) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    _W["cfg"], _W["spec"] = cfg, spec


def _one(task: tuple[int, RealThrow, bool]) -> dict[str, Any]:
    i, t, feasible = task
    return {"throw": i, **rest_certificate(_W["cfg"], _W["spec"], t, feasible)}


def _run(cfg: Config, spec: CampaignSpec, tasks: list[tuple[int, RealThrow, bool]], workers: int
         ) -> Iterator[dict[str, Any]]:
    if workers <= 1:
        _W["cfg"], _W["spec"] = cfg, spec
        yield from (_one(t) for t in tasks)
        return
    yield from fork_pool_map(_one, tasks, workers, _init, (cfg, spec))


def read_verdicts(path: Path) -> dict[int, dict[str, Any]]:
    """The rows of an output file by throw index (values parsed as the campaign's CSV)."""
    if not path.exists():
        return {}
    out: dict[int, dict[str, Any]] = {}
    with path.open(encoding="utf-8") as f:
        for raw in csv.DictReader(f):
            if None in raw.values():          # a partial last line
                continue
            row: dict[str, Any] = {"throw": int(raw["throw"])}
            for k in REST_COLUMNS:
                v = raw[k]
                row[k] = None if v == "" else (v == "true") if k == "feasible_plan_rest" else float(v)
            out[row["throw"]] = row
    return out


def bin_table(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per momentum_ratio bin: throws, plan- and rest-certified, firmware success over each."""
    table = []
    for lo, hi in itertools.pairwise(MOMENTUM_BINS):
        b = [r for r in rows if lo <= (r["momentum_ratio"] if r["momentum_ratio"] is not None else -1) < hi]
        plan = [r for r in b if r["feasible_plan"]]
        rest = [r for r in b if r["feasible_plan_rest"]]
        table.append({"bin": f"[{lo:g}, {hi:g})", "throws": len(b),
                      "plan": len(plan), "plan_landed": sum(1 for r in plan if r["success"]),
                      "rest": len(rest), "rest_landed": sum(1 for r in rest if r["success"])})
    return table


def report(campaign_rows: list[dict[str, Any]], verdicts: dict[int, dict[str, Any]]) -> dict[str, Any]:
    rows = [{**r, **verdicts[r["throw"]]} for r in campaign_rows if r["throw"] in verdicts]
    rest = [r for r in rows if r["feasible_plan_rest"]]
    plan = [r for r in rows if r["feasible_plan"]]
    flown = [r["plan_rest_cpu_s"] for r in rows if r["plan_rest_cpu_s"] is not None]

    def rate(sel: list[dict[str, Any]]) -> float | None:
        return round(sum(r["success"] for r in sel) / len(sel), 4) if sel else None

    return {
        "throws": len(rows),
        "feasible_plan": len(plan),
        "success_rate_feasible_plan": rate(plan),
        "feasible_plan_rest": len(rest),
        "success_rate_feasible_plan_rest": rate(rest),
        "rest_not_plan": sum(1 for r in rest if not r["feasible_plan"]),
        "plan_rest_cpu_s": round(sum(flown), 3),
        "plan_rest_cpu_s_per_flown": round(sum(flown) / len(flown), 3) if flown else None,
        "by_momentum_ratio": bin_table(rows),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.campaigns.rest_study",
                                 description=(__doc__ or "").split("\n")[0])
    ap.add_argument("dir", help="a campaign directory (campaign.json, throws.csv)")
    ap.add_argument("--out", required=True,
                    help="the verdicts' CSV (appended; a rerun skips the done throws)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--config", default=None, help="the campaign's configuration (default config/agro.toml)")
    args = ap.parse_args(argv)
    d = Path(args.dir)
    try:
        spec_raw = json.loads((d / SPEC_FILE).read_text(encoding="utf-8"))
        spec = CampaignSpec(**{**spec_raw, "plan": True})
        campaign_rows = read_rows(d / "throws.csv")
    except (OSError, ValueError, TypeError, CampaignError) as exc:
        print(f"rest_study: {d}: expected a campaign directory ({exc})", file=sys.stderr)
        return 2
    cfg = load_config(args.config)
    out = Path(args.out)
    done = read_verdicts(out)
    throws = spec.throw_list()
    tasks = [(r["throw"], throws[r["throw"]], bool(r["feasible"])) for r in campaign_rows
             if r["throw"] not in done]
    load0 = os.getloadavg()
    wall0 = time.monotonic()
    new = not out.exists() or out.stat().st_size == 0
    with out.open("a", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        if new:
            w.writerow(_OUT_COLUMNS)
        for n, row in enumerate(_run(cfg, spec, tasks, args.workers), 1):
            w.writerow([format_cell(row[k]) for k in _OUT_COLUMNS])
            f.flush()
            os.fsync(f.fileno())
            done[row["throw"]] = row
            if n % 50 == 0:
                print(f"  {n}/{len(tasks)} throws, {time.monotonic() - wall0:.0f} s", file=sys.stderr,
                      flush=True)
    rep = report(campaign_rows, done)
    rep.update(new_throws=len(tasks), wall_s=round(time.monotonic() - wall0, 1), workers=args.workers,
               loadavg_start=[round(v, 2) for v in load0], loadavg_end=[round(v, 2) for v in os.getloadavg()],
               date=time.strftime("%Y-%m-%d %H:%M:%S %z"))
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
