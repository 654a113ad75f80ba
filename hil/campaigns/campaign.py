"""Campaigns: thousands of realistic throws of the unchanged firmware, each judged against physics.

A campaign draws ``throws`` throws from the realistic distribution of :mod:`hil.campaigns.realistic`
(its ranges are :class:`CampaignSpec` fields), flies each with the unchanged firmware in lockstep
HIL (:func:`hil.runners.lockstep.run_lockstep`), judges it with the Monte Carlo criterion (|roll|, |pitch|
≤ 1° at impact, no FAULT) and with the law-independent oracle — the relaxation of
:mod:`hil.campaigns.feasibility` (``feasible = false``: no law can land it) and, unless the spec's
``plan`` is off, the certificate of :mod:`hil.campaigns.certificate` (``feasible_plan = true``: an
omniscient planner landed it on the same plant) and its T-agnostic restriction
(``feasible_plan_rest = true``: the planner brought roll and pitch to level and at rest before
impact and held them, a landing that does not depend on when the impact comes) — and appends
one row per throw as it finishes to ``DIR/throws.csv``.

Storage (docs/campaigns.md): CSV, one line per throw, appended, flushed and ``fsync``'d as each
throw finishes, so a campaign stopped at any point (Ctrl-C, a killed job, a lost node) keeps every
row it reported and ``--resume`` flies exactly the missing throw indices. A partial last line (a
crash in the middle of a write) is cut off on resume. ``DIR/campaign.json`` holds the spec (a
resume must match it, ``throws`` may grow: throw i is the same draw for any N; a key it lacks, written
before the key existed, counts as its default), ``DIR/summary.json`` the result. A CSV written
before the planner's columns existed is resumed: its header gains the new columns, its old rows
keep them empty (no verdict). CSV needs no extra dependency and is read by pandas, pyarrow, DuckDB
and a spreadsheet.

Throw i is a pure function of (config, spec, i): the row's values (all but ``cpu_s``) do not
depend on the executor, the worker count or the order of completion.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

from firmware_py.config import Config
from firmware_py.errors import AgroError
from hil.campaigns.certificate import REST_RATE_RAD_S, certify_throw
from hil.campaigns.feasibility import throw_feasibility
from hil.campaigns.realistic import SUCCESS_DEG, RealThrow, sample_real_throws
from hil.robot.body import Throw
from hil.runners.lockstep import run_lockstep
from hil.scenario import Scenario, load_scenario

ROWS_FILE = "throws.csv"
SPEC_FILE = "campaign.json"
SUMMARY_FILE = "summary.json"
PLOT_FILE = "campaign.png"
RAY_START_ATTEMPTS = 3         # local cluster start-ups tried (Ray gives its raylet a fixed 30 s)
WHEEL_AT_LIMIT = 0.98          # a wheel reached this share of the speed limit: momentum exhausted

# The row, in file order. Add columns at the end; never rename (other tools read these files).
COLUMNS = (
    "throw", "seed", "law", "scenario",
    "roll0_deg", "pitch0_deg", "yaw0_deg", "p0_rad_s", "q0_rad_s", "r0_rad_s",
    "inertia_scale", "bias_x_rad_s", "bias_y_rad_s", "bias_z_rad_s",
    "success", "impact_roll_deg", "impact_pitch_deg", "impact_tilt_deg", "fault_reason",
    "control_start_ms", "settle_5deg_ms", "settle_1deg_ms", "peak_wheel_speed_rad_s", "wheel_at_limit",
    "tv_nm_per_ms", "reversals",
    "feasible", "feasible_rest", "momentum_ratio", "t_min_s", "time_to_impact_s",
    "sim_s", "cpu_s",
    "feasible_plan", "plan_tilt_deg", "plan_peak_wheel_rad_s", "plan_cpu_s",
    "feasible_plan_rest", "plan_rest_tilt_deg", "plan_rest_rate_rad_s", "plan_rest_cpu_s",
)
REST_COLUMNS = ("feasible_plan_rest", "plan_rest_tilt_deg", "plan_rest_rate_rad_s", "plan_rest_cpu_s")
# differ run to run; the rest is a function of (spec, throw)
TIMING_COLUMNS = ("cpu_s", "plan_cpu_s", "plan_rest_cpu_s")
_BOOL = ("success", "wheel_at_limit", "feasible", "feasible_rest", "feasible_plan", "feasible_plan_rest")
_INT = ("throw", "seed", "reversals")
_STR = ("law", "scenario", "fault_reason")


class CampaignError(AgroError, ValueError):
    """A campaign that cannot start or resume (the message names the file / key / flag)."""


@dataclass(frozen=True)
class CampaignSpec:
    """What a campaign flies. The distribution's ranges default to :mod:`hil.campaigns.realistic`'s."""

    throws: int
    scenario: str = "paper-realistic"
    law: str = "sbs"
    seed: int = 0
    angle_deg: float = 45.0            # initial roll, pitch, yaw uniform in ±angle_deg
    rate_rad_s: float = 3.0            # initial body rates uniform in ±rate_rad_s
    inertia_scale_min: float = 0.8     # true inertia / configured, uniform in [min, max]
    inertia_scale_max: float = 1.2
    bias_rad_s: float = 0.003          # IMU rate bias per axis uniform in ±bias_rad_s
    height_m: float = 1.0              # release height and upward speed of the toss
    vz0_m_s: float = 4.1
    plan: bool = True                  # the planner's certificates (feasible_plan, _rest); False: --no-plan

    def throw_list(self) -> list[RealThrow]:
        return sample_real_throws(self.throws, self.seed, self.angle_deg, self.rate_rad_s,
                                  (self.inertia_scale_min, self.inertia_scale_max), self.bias_rad_s)

    @property
    def vertical(self) -> Throw:
        return Throw(release_s=0.05, height_m=self.height_m, vz0_m_s=self.vz0_m_s)

    def resume_key(self) -> dict[str, Any]:
        """Everything but ``throws``: a resumed campaign must agree on it."""
        d = asdict(self)
        d.pop("throws")
        return d


# ------------------------------------------------------------------ one throw ---
@lru_cache(maxsize=8)
def _base_scenario(name: str, motors: tuple[str, ...], buses: tuple[str, ...]) -> Scenario:
    return load_scenario(name, motor_names=motors, bus_names=buses)


def campaign_scenario(cfg: Config, spec: CampaignSpec, t: RealThrow) -> Scenario:
    """:func:`hil.campaigns.realistic.throw_scenario` of ``t`` on the spec's scenario and toss (the
    base scenario parsed once per process)."""
    base = _base_scenario(spec.scenario, tuple(m.name for m in cfg.motors),
                          tuple(b.name for b in cfg.can.buses))
    return replace(base, name="campaign", x0_deg=t.x0_deg, rates0_rad_s=t.rates0_rad_s, throw=spec.vertical,
                   robot=replace(base.robot, inertia_scale=t.inertia_scale),
                   imu=replace(base.imu, bias_rate_rad_s=t.bias_rad_s), faults=(), duration_s=0.0)


def rest_certificate(cfg: Config, spec: CampaignSpec, t: RealThrow, relaxed_feasible: bool) -> dict[str, Any]:
    """The :data:`REST_COLUMNS` of throw ``t``: the planner's rest certificate
    (:func:`hil.campaigns.certificate.certify_throw` with ``rest_rate_rad_s``). A throw the relaxation
    rules out is not flown (it cannot be landed, so not at rest either)."""
    if not relaxed_feasible:
        return {"feasible_plan_rest": False, "plan_rest_tilt_deg": None, "plan_rest_rate_rad_s": None,
                "plan_rest_cpu_s": None}
    sc = campaign_scenario(cfg, spec, t)
    v = certify_throw(cfg.robot, sc.robot, sc.throw, [math.radians(a) for a in t.x0_deg], t.rates0_rad_s,
                      math.radians(SUCCESS_DEG), rest_rate_rad_s=REST_RATE_RAD_S)
    return {"feasible_plan_rest": v.feasible_plan, "plan_rest_tilt_deg": v.plan_tilt_deg,
            "plan_rest_rate_rad_s": v.plan_rate_rad_s, "plan_rest_cpu_s": v.cpu_s}


def fly_throw(cfg: Config, spec: CampaignSpec, index: int, t: RealThrow) -> dict[str, Any]:
    """Fly throw ``index`` (drawn as ``t``) and return its row (keys :data:`COLUMNS`)."""
    cpu0 = time.process_time()
    sc = campaign_scenario(cfg, spec, t)
    res = run_lockstep(cfg, sc, spec.law, seed=t.seed)
    s = res.summary()
    at = s.get("impact_attitude_deg")
    fault = str(s.get("fault_reason") or "")
    ok = at is not None and not fault and abs(at[0]) <= SUCCESS_DEG and abs(at[1]) <= SUCCESS_DEG
    w_lim = sc.robot.wheel_speed_limit_rad_s or cfg.robot.wheel_speed_limit_rad_s
    phys = replace(cfg.robot, wheel_speed_limit_rad_s=w_lim)
    feas = throw_feasibility(phys, tuple(math.radians(v) for v in t.x0_deg),  # type: ignore[arg-type]
                             t.rates0_rad_s, t.inertia_scale, sc.throw.impact_time_s,
                             math.radians(SUCCESS_DEG))
    plan: dict[str, Any] = {"feasible_plan": None, "plan_tilt_deg": None, "plan_peak_wheel_rad_s": None,
                            "plan_cpu_s": None}
    if spec.plan and not feas.feasible:
        plan["feasible_plan"] = False          # the relaxation proves it: no control lands it, none flown
    elif spec.plan:
        v = certify_throw(cfg.robot, sc.robot, sc.throw, [math.radians(a) for a in t.x0_deg],
                          t.rates0_rad_s, math.radians(SUCCESS_DEG))
        plan = {"feasible_plan": v.feasible_plan, "plan_tilt_deg": v.plan_tilt_deg,
                "plan_peak_wheel_rad_s": v.plan_peak_wheel_rad_s, "plan_cpu_s": v.cpu_s}
    rest = (rest_certificate(cfg, spec, t, feas.feasible) if spec.plan
            else dict.fromkeys(REST_COLUMNS))
    settle = s.get("settle_ms") or {}
    peak_w = float(s.get("peak_wheel_speed_rad_s", 0.0))
    row: dict[str, Any] = {
        "throw": index, "seed": t.seed, "law": spec.law, "scenario": spec.scenario,
        "roll0_deg": t.x0_deg[0], "pitch0_deg": t.x0_deg[1], "yaw0_deg": t.x0_deg[2],
        "p0_rad_s": t.rates0_rad_s[0], "q0_rad_s": t.rates0_rad_s[1], "r0_rad_s": t.rates0_rad_s[2],
        "inertia_scale": t.inertia_scale,
        "bias_x_rad_s": t.bias_rad_s[0], "bias_y_rad_s": t.bias_rad_s[1], "bias_z_rad_s": t.bias_rad_s[2],
        "success": bool(ok),
        "impact_roll_deg": at[0] if at is not None else None,
        "impact_pitch_deg": at[1] if at is not None else None,
        "impact_tilt_deg": max(abs(at[0]), abs(at[1])) if at is not None else None,
        "fault_reason": fault,
        "control_start_ms": s.get("control_start_ms"),
        "settle_5deg_ms": settle.get("5"), "settle_1deg_ms": settle.get("1"),
        "peak_wheel_speed_rad_s": peak_w, "wheel_at_limit": peak_w >= WHEEL_AT_LIMIT * w_lim,
        "tv_nm_per_ms": max(s["torque_tv_nm_per_ms"]), "reversals": int(max(s["torque_reversals"])),
        "feasible": feas.feasible, "feasible_rest": feas.feasible_rest,
        "momentum_ratio": feas.momentum_ratio, "t_min_s": feas.t_min_s,
        "time_to_impact_s": feas.time_to_impact_s,
        "sim_s": res.sim_s,
        "cpu_s": time.process_time() - cpu0 - (plan["plan_cpu_s"] or 0.0) - (rest["plan_rest_cpu_s"] or 0.0),
    }
    row.update(plan)
    row.update(rest)
    return row


# ------------------------------------------------------------------ rows on disk ---
def format_cell(v: Any) -> str:
    """CSV text of one value: repr of floats (round-trips exactly), true/false, empty for None."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def parse_row(raw: dict[str, str]) -> dict[str, Any]:
    """A CSV row back into Python values (the inverse of :func:`format_cell` per column)."""
    out: dict[str, Any] = {}
    for k in COLUMNS:
        v = raw.get(k, "")
        if k in _STR:
            out[k] = v
        elif v == "":
            out[k] = None
        elif k in _BOOL:
            out[k] = v == "true"
        elif k in _INT:
            out[k] = int(v)
        else:
            out[k] = float(v)
    return out


class RowWriter:
    """Appends rows to ``DIR/throws.csv``; each row is flushed and fsync'd before it counts."""

    def __init__(self, path: Path) -> None:
        new = not path.exists() or path.stat().st_size == 0
        self._f = path.open("a", newline="", encoding="utf-8")
        self._w = csv.writer(self._f, lineterminator="\n")
        if new:
            self._w.writerow(COLUMNS)
            self._sync()

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def write(self, row: dict[str, Any]) -> None:
        self._w.writerow([format_cell(row[k]) for k in COLUMNS])
        self._sync()

    def close(self) -> None:
        self._f.close()


def read_rows(path: Path, *, repair: bool = False) -> list[dict[str, Any]]:
    """The complete rows of a campaign's CSV. ``repair``: cut a partial last line off the file, and
    bring a header of an older version (a prefix of :data:`COLUMNS`) up to date (rows rewritten with
    the new columns empty)."""
    if not path.exists():
        return []
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        if repair:
            with path.open("r+b") as f:
                f.truncate(cut)
        data = data[:cut]
    lines = data.decode("utf-8").splitlines()
    if not lines:
        return []
    header = tuple(next(csv.reader([lines[0]])))
    if header != COLUMNS[:len(header)] or len(header) < COLUMNS.index("cpu_s") + 1:
        raise CampaignError(f"{path}: header: expected the columns {','.join(COLUMNS)}, "
                            f"found {','.join(header)}")
    rows = [parse_row(r) for r in csv.DictReader(lines)]
    if header != COLUMNS and repair:
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(COLUMNS)
            for r in rows:
                w.writerow([format_cell(r[k]) for k in COLUMNS])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    return rows


def prepare_dir(out: Path, spec: CampaignSpec, resume: bool) -> list[dict[str, Any]]:
    """Create / check DIR and return the rows already flown (resume) — see the module docstring."""
    rows_path, spec_path = out / ROWS_FILE, out / SPEC_FILE
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out: expected a directory, found the file {str(out)!r}")
    out.mkdir(parents=True, exist_ok=True)
    if spec_path.exists():
        try:
            old = json.loads(spec_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise CampaignError(f"{spec_path}: unreadable campaign spec ({exc})") from exc
        if not resume:
            raise CampaignError(f"--out: {str(out)!r} already holds a campaign ({SPEC_FILE}); "
                                f"expected --resume or an empty directory")
        mine = spec.resume_key()
        defaults = asdict(CampaignSpec(throws=1))
        for k, v in mine.items():
            if old.get(k, defaults[k]) != v:
                raise CampaignError(f"--resume: {k} = {v!r} differs from {old.get(k)!r} in {spec_path}")
    elif rows_path.exists() and rows_path.stat().st_size > 0:
        raise CampaignError(f"--out: {rows_path} exists without {SPEC_FILE}; expected a campaign directory")
    spec_path.write_text(json.dumps(asdict(spec), indent=1) + "\n", encoding="utf-8")
    rows = read_rows(rows_path, repair=True)
    return [r for r in rows if r["throw"] < spec.throws]


# ------------------------------------------------------------------ summary ---
def summarize(spec: CampaignSpec, rows: list[dict[str, Any]], *, wall_s: float = 0.0,
              complete: bool = True, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Success over all throws and over the feasible ones, failure causes, speed."""
    n = len(rows)
    ok = sum(1 for r in rows if r["success"])
    feas = [r for r in rows if r["feasible"]]
    rest = [r for r in rows if r["feasible_rest"]]
    judged = [r for r in rows if r.get("feasible_plan") is not None]
    planned = [r for r in judged if r["feasible_plan"]]
    judged_rest = [r for r in rows if r.get("feasible_plan_rest") is not None]
    rested = [r for r in judged_rest if r["feasible_plan_rest"]]
    failed = [r for r in rows if not r["success"]]
    cpu = sum(r["cpu_s"] or 0.0 for r in rows)
    sim = sum(r["sim_s"] or 0.0 for r in rows)

    def rate(k: int, m: int) -> float | None:
        return round(k / m, 4) if m else None

    out: dict[str, Any] = {
        "spec": asdict(spec),
        "complete": complete and n == spec.throws,
        "throws_done": n,
        "success": ok,
        "success_rate": rate(ok, n),
        "feasible": len(feas),
        "success_rate_feasible": rate(sum(1 for r in feas if r["success"]), len(feas)),
        "infeasible_landed": sum(1 for r in rows if r["success"] and not r["feasible"]),
        "feasible_rest": len(rest),
        "success_rate_feasible_rest": rate(sum(1 for r in rest if r["success"]), len(rest)),
        "landed_not_restable": sum(1 for r in rows if r["success"] and not r["feasible_rest"]),
        "plan_verdicts": len(judged),
        "feasible_plan": len(planned),
        "success_rate_feasible_plan": rate(sum(1 for r in planned if r["success"]), len(planned)),
        "landed_not_planned": sum(1 for r in judged if r["success"] and not r["feasible_plan"]),
        "planned_not_landed": sum(1 for r in planned if not r["success"]),
        "plan_tilt_deg_p90": _pct([r.get("plan_tilt_deg") for r in judged], 90),
        "plan_cpu_s": round(sum(r.get("plan_cpu_s") or 0.0 for r in rows), 3),
        "plan_rest_verdicts": len(judged_rest),
        "feasible_plan_rest": len(rested),
        "success_rate_feasible_plan_rest": rate(sum(1 for r in rested if r["success"]), len(rested)),
        "rested_not_landed": sum(1 for r in rested if not r["success"]),
        # the rest flight is a landing too: throws it lands that the landing planner missed
        "rested_not_planned": sum(1 for r in rested if r.get("feasible_plan") is False),
        "plan_rest_cpu_s": round(sum(r.get("plan_rest_cpu_s") or 0.0 for r in rows), 3),
        "failures": {
            "fault": sum(1 for r in failed if r["fault_reason"]),
            "wheel_at_limit": sum(1 for r in failed if r["wheel_at_limit"]),
            "not_feasible_rest": sum(1 for r in failed if not r["feasible_rest"]),
        },
        "impact_tilt_deg_p50": _pct([r["impact_tilt_deg"] for r in rows], 50),
        "impact_tilt_deg_p90": _pct([r["impact_tilt_deg"] for r in rows], 90),
        "sim_s": round(sim, 3),
        "cpu_s": round(cpu, 3),
        "sim_per_cpu": round(sim / cpu, 3) if cpu > 0 else None,
    }
    if wall_s > 0:
        out["wall_s"] = round(wall_s, 3)
    if extra:
        out.update(extra)
    return out


def _pct(vals: Iterable[float | None], q: float) -> float | None:
    v = sorted(x for x in vals if x is not None)
    if not v:
        return None
    k = max(0, min(len(v) - 1, math.ceil(q / 100 * len(v)) - 1))    # nearest rank
    return round(v[k], 4)


def format_summary(s: dict[str, Any]) -> list[str]:
    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f} %"

    sp = s["spec"]
    lines = [f"campaign: {s['throws_done']}/{sp['throws']} throws of {sp['scenario']}, law {sp['law']}, "
             f"seed {sp['seed']}{'' if s['complete'] else ' (incomplete)'}",
             f"  success {s['success']}/{s['throws_done']} = {pct(s['success_rate'])}   "
             f"over feasible ({s['feasible']}): {pct(s['success_rate_feasible'])}   "
             f"over rest-to-rest feasible ({s['feasible_rest']}): {pct(s['success_rate_feasible_rest'])}",
             f"  failures: {s['failures']['fault']} faulted, {s['failures']['wheel_at_limit']} with a "
             f"wheel at its speed limit, {s['failures']['not_feasible_rest']} not restable before impact; "
             f"impact tilt p50 {s['impact_tilt_deg_p50']} p90 {s['impact_tilt_deg_p90']} deg"]
    if s.get("plan_verdicts"):
        lines.append(f"  planner certifies {s['feasible_plan']}/{s['plan_verdicts']}: success over them "
                     f"{pct(s['success_rate_feasible_plan'])}, {s['planned_not_landed']} certified not "
                     f"landed, {s['landed_not_planned']} landed not certified; "
                     f"planner {s['plan_cpu_s']:.0f} s CPU")
    if s.get("plan_rest_verdicts"):
        lines.append(f"  planner certifies at rest (T-agnostic) {s['feasible_plan_rest']}/"
                     f"{s['plan_rest_verdicts']}: success over them "
                     f"{pct(s['success_rate_feasible_plan_rest'])}, {s['rested_not_landed']} not landed; "
                     f"rest planner {s['plan_rest_cpu_s']:.0f} s CPU")
    if s.get("sim_per_cpu") is not None:
        tail = f"  lockstep {s['sim_per_cpu']:.2f} x real time per core (sim_s / cpu_s)"
        if s.get("wall_s"):
            tail += f", {s['throws_done_now'] / s['wall_s']:.2f} throws/s" if s.get("throws_done_now") else ""
            tail += f", wall {s['wall_s']:.0f} s"
        if s.get("loadavg_start") is not None:
            tail += f", load {s['loadavg_start']} -> {s['loadavg_end']}"
        lines.append(tail)
    return lines


# ------------------------------------------------------------------ executors ---
Task = tuple[int, RealThrow]
_WORKER: dict[str, Any] = {}


def _worker_init(cfg: Config, spec: CampaignSpec) -> None:
    """Pool worker set-up: ignore SIGINT (the parent decides), die with the parent (Linux)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)     # the pool's terminate() ends a worker quietly
    _die_with_parent()
    _WORKER["cfg"], _WORKER["spec"] = cfg, spec


def _die_with_parent() -> None:
    """PR_SET_PDEATHSIG = SIGKILL: a worker never outlives a killed campaign (Linux only)."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)     # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_fly(task: Task) -> dict[str, Any]:
    return fly_throw(_WORKER["cfg"], _WORKER["spec"], task[0], task[1])


def run_local(cfg: Config, spec: CampaignSpec, tasks: list[Task], workers: int) -> Iterator[dict[str, Any]]:
    """Rows as throws finish, in this process (1 worker) or a fork pool of ``workers`` processes.
    Closing the generator (or Ctrl-C in the consumer) terminates and joins the pool."""
    if workers <= 1:
        for i, t in tasks:
            yield fly_throw(cfg, spec, i, t)
        return
    yield from fork_pool_map(_worker_fly, tasks, workers, _worker_init, (cfg, spec))


def fork_pool_map(fn: Callable[[Any], dict[str, Any]], tasks: Sequence[Any], workers: int,
                  init: Callable[..., None], initargs: tuple[Any, ...]) -> Iterator[dict[str, Any]]:
    """``fn(task)`` over a fork pool of ``workers`` processes (each set up by ``init(*initargs)``),
    results as they finish; closing the generator (or Ctrl-C in the consumer) terminates and joins
    the pool."""
    import multiprocessing

    pool = multiprocessing.get_context("fork").Pool(workers, initializer=init, initargs=initargs)
    try:
        yield from pool.imap_unordered(fn, tasks, chunksize=1)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def run_ray(cfg: Config, spec: CampaignSpec, tasks: list[Task], workers: int, address: str | None
            ) -> Iterator[dict[str, Any]]:
    """Rows as throws finish on a Ray cluster (``address``; None = a local cluster of ``workers``
    CPUs). At most 2 tasks per CPU are in flight (bounded memory for 100 000 throws); closing the
    generator cancels the rest and disconnects (a local cluster Ray started is shut down)."""
    try:
        import ray  # type: ignore[import-not-found, unused-ignore]
    except ImportError as exc:
        raise CampaignError("--executor ray: ray is not installed (pip install -e '.[cluster]')") from exc
    kw: dict[str, Any] = {"include_dashboard": False, "logging_level": "ERROR", "log_to_driver": False}
    if address is None:
        kw["num_cpus"] = max(1, workers)
    else:
        import drivers
        import firmware_py
        import hil

        kw["address"] = address
        kw["runtime_env"] = {"py_modules": [firmware_py, drivers, hil]}
    for attempt in range(1, RAY_START_ATTEMPTS + 1):
        try:
            ray.init(**kw)
            break
        except Exception as exc:  # ray raises plain Exception when its node does not come up in 30 s
            ray.shutdown()
            if address is None and attempt < RAY_START_ATTEMPTS and "timed out" in str(exc):
                continue          # a loaded machine: the local raylet missed Ray's fixed 30 s start window
            where = f"the Ray cluster {address!r}" if address else "a local Ray cluster"
            raise CampaignError(f"--executor ray: could not start or reach {where} "
                                f"({type(exc).__name__}: {exc})") from exc
    try:
        remote = ray.remote(num_cpus=1, max_retries=2)(fly_throw)
        cfg_ref, spec_ref = ray.put(cfg), ray.put(spec)
        window = 2 * max(1, int(ray.cluster_resources().get("CPU", workers)))
        todo = list(reversed(tasks))
        pending: list[Any] = []
        try:
            while todo or pending:
                while todo and len(pending) < window:
                    i, t = todo.pop()
                    pending.append(remote.remote(cfg_ref, spec_ref, i, t))
                done, pending = ray.wait(pending, num_returns=1)
                yield ray.get(done[0])
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    finally:
        ray.shutdown()


# ------------------------------------------------------------------ the campaign ---
def run_campaign(cfg: Config, spec: CampaignSpec, out: Path, *, executor: str = "local", workers: int = 1,
                 address: str | None = None, resume: bool = False,
                 on_row: Callable[[dict[str, Any], int, int], None] | None = None) -> dict[str, Any]:
    """Fly the campaign into ``out``; returns the summary (also written to DIR/summary.json).

    ``on_row(row, done, ok)`` after each row is on disk (the progress bar). KeyboardInterrupt
    stops it cleanly: workers are terminated, the summary is written with ``complete: false``,
    and the interrupt propagates.
    """
    if spec.plan:
        try:
            import scipy.optimize  # noqa: F401  (the planner's linprog; checked before any throw flies)
        except ImportError as exc:
            raise CampaignError("the planner oracle needs scipy (pip install -e '.[sim]'); "
                                "expected scipy installed or --no-plan") from exc
    rows = prepare_dir(out, spec, resume)
    done = {r["throw"] for r in rows}
    throws = spec.throw_list()
    tasks = [(i, throws[i]) for i in range(spec.throws) if i not in done]
    load0 = [round(v, 2) for v in os.getloadavg()]
    wall0 = time.monotonic()
    n_new = 0
    ok = sum(1 for r in rows if r["success"])
    writer = RowWriter(out / ROWS_FILE)
    source = (run_ray(cfg, spec, tasks, workers, address) if executor == "ray"
              else run_local(cfg, spec, tasks, workers))
    interrupted = False
    try:
        for row in source:
            writer.write(row)
            rows.append(row)
            n_new += 1
            ok += bool(row["success"])
            if on_row is not None:
                on_row(row, len(rows), ok)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        close = getattr(source, "close", None)
        if close is not None:
            close()
        writer.close()
        wall = time.monotonic() - wall0
        extra = {"executor": executor, "workers": workers, "throws_done_now": n_new,
                 "throws_per_s": round(n_new / wall, 3) if wall > 0 else None,
                 "loadavg_start": load0, "loadavg_end": [round(v, 2) for v in os.getloadavg()],
                 "cpu_count": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M:%S %z"),
                 "interrupted": interrupted}
        if interrupted:
            # the file is the record: an interrupt between a row's write and its append must not
            # leave the summary one row short of the CSV
            rows = read_rows(out / ROWS_FILE, repair=True)
        summary = summarize(spec, sorted(rows, key=lambda r: r["throw"]), wall_s=wall,
                            complete=not interrupted, extra=extra)
        (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    return summary


__all__ = ["COLUMNS", "REST_COLUMNS", "CampaignError", "CampaignSpec", "RowWriter", "fly_throw",
           "format_summary", "prepare_dir", "read_rows", "rest_certificate", "run_campaign", "summarize"]
