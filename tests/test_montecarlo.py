"""The vectorized Monte Carlo simulator against the scalar one, and its success accounting."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from firmware_py.config import Config
from hil.campaigns.batch import (
    BATCH_LAWS,
    BatchLaw,
    BatchPlant,
    Throws,
    run_monte_carlo,
    sample_throws,
    simulate_batch,
    success_mask,
    success_summary,
    true_model,
)
from hil.robot.plant import rk4_period
from hil.runners.offline import simulate

# Hand-picked throws: the paper IC, a tumbling one, mixed signs, a near-envelope corner.
X0_DEG = np.array([[-22.5, 22.5, 0.0], [10.0, -30.0, 40.0], [44.0, 44.0, -44.0], [-5.0, 3.0, 20.0]])
RATES = np.array([[0.0, 0.0, 0.0], [2.5, -1.0, 3.0], [-3.0, 3.0, -3.0], [0.5, 0.2, -2.0]])
SCALE = np.array([[1.0, 1.0, 1.0], [0.8, 1.2, 1.1], [1.2, 0.8, 0.9], [0.95, 1.05, 0.85]])


def hand_throws() -> Throws:
    # np.radians and math.radians are both x · (π/180): the two simulators start bit-identical.
    return Throws(np.radians(X0_DEG), RATES.copy(), SCALE.copy())


# The laws that reuse the firmware's per-axis arithmetic; mintime's batch twin is an independent
# implementation, checked against the scalar law in tests/test_mintime_batch.py.
@pytest.mark.parametrize("law", sorted(set(BATCH_LAWS) - {"mintime"}))
def test_batch_matches_scalar_simulate(cfg: Config, law: str) -> None:
    """An independent second implementation: same IC and inertia → same trajectory to 1e-9 rad.

    bs (K2 = 1800 at 1 kHz, K2·T = 1.8) amplifies a 1e-16 rounding difference to ~1e-6 rad within
    0.4 s on some throws, so BatchPlant evaluates each RK4 expression in the scalar plant's order.
    """
    th = hand_throws()
    res = simulate_batch(cfg, law, th, duration_s=1.0, record=True)
    assert res.x_traj_rad is not None and res.u_traj_nm is not None
    for j in range(th.n):
        ref = simulate(cfg, law, x0_deg=X0_DEG[j], rates0_rad_s=RATES[j],
                       plant_model=true_model(cfg, SCALE[j]))
        np.testing.assert_allclose(res.x_traj_rad[:, j], ref.x_rad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.rates_final_rad_s[j], ref.rates_rad_s[-1], rtol=0, atol=1e-8)
        np.testing.assert_allclose(res.u_traj_nm[:, j], ref.u_nm, rtol=0, atol=1e-6)
        np.testing.assert_allclose(res.peak_torque_nm[j], np.max(np.abs(ref.u_nm), axis=0), rtol=0, atol=1e-6)


def test_batch_plant_matches_reference_rk4() -> None:
    """The in-place BatchPlant step equals hil.robot.plant.rk4_period (written independently)."""
    rng = np.random.default_rng(7)
    n = 50
    c = rng.uniform(-0.9, 0.4, (3, n))
    inv = rng.uniform(0.5, 1.3, (3, n))
    x0 = rng.uniform(-1, 1, (3, n))
    w0 = rng.uniform(-6, 6, (3, n))
    u = rng.uniform(-32, 32, (3, n))
    plant = BatchPlant(c, inv, x0, w0, 1e-3, 7)
    s: tuple[np.ndarray, ...] = (*x0, *w0)
    for _ in range(20):
        plant.advance(u)
        s = rk4_period(s, list(u), (0.0, 0.0, 0.0), list(c), list(inv), 1e-3, 7)
    np.testing.assert_allclose(plant.x, np.stack(s[:3]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.w, np.stack(s[3:]), rtol=0, atol=1e-11)


def test_true_model_scales_inertia(cfg: Config) -> None:
    from firmware_py.model import AxisModel

    nominal = AxisModel.nominal(cfg.robot)
    m = true_model(cfg, (1.2, 1.2, 1.2))
    for i in range(3):
        assert m.j1[i] == pytest.approx(1.2 * nominal.j1[i], rel=1e-12)
        assert m.coriolis[i] == pytest.approx(nominal.coriolis[i], rel=1e-12)  # J2/J1 is scale free
    m2 = true_model(cfg, (0.8, 1.0, 1.0))
    assert m2.j1[0] == pytest.approx(0.8 * nominal.j1[0], rel=1e-12)
    assert m2.j1[1] == pytest.approx(nominal.j1[1], rel=1e-12)


def test_success_accounting_hand_checked() -> None:
    tol = math.radians(1.0)
    x = np.array([
        [0.0, 0.0, 0.0],             # success, yaw in
        [0.99 * tol, -0.99 * tol, 5 * tol],   # success, yaw out
        [1.01 * tol, 0.0, 0.0],      # roll out
        [0.0, -1.5 * tol, 0.0],      # pitch out
        [tol, tol, tol],             # boundary counts as inside
    ])
    assert success_mask(x).tolist() == [True, True, False, False, True]
    s = success_summary(x)
    assert s == {"success": 3 / 5, "yaw_within_tol": 4 / 5, "all_axes": 2 / 5}


def test_sample_throws_envelope_and_seed() -> None:
    a = sample_throws(2000, seed=5)
    b = sample_throws(2000, seed=5)
    np.testing.assert_array_equal(a.x0_rad, b.x0_rad)
    assert np.all(np.abs(a.x0_rad) <= math.radians(45.0))
    assert np.all(np.abs(a.rates0_rad_s) <= 3.0)
    assert np.all((a.inertia_scale >= 0.8) & (a.inertia_scale <= 1.2))
    # Uniform over the box: every octant of the attitude box is populated.
    assert np.degrees(a.x0_rad).max() > 40 and np.degrees(a.x0_rad).min() < -40
    assert not np.array_equal(a.x0_rad, sample_throws(2000, seed=6).x0_rad)


def test_monte_carlo_independent_of_workers_and_chunks(cfg: Config) -> None:
    one = run_monte_carlo(cfg, ["pd", "abs"], 40, seed=2, duration_s=0.3, workers=1, chunk=40)
    two = run_monte_carlo(cfg, ["pd", "abs"], 40, seed=2, duration_s=0.3, workers=2, chunk=15)
    for law in ("pd", "abs"):
        np.testing.assert_allclose(one.x_final_rad[law], two.x_final_rad[law], rtol=0, atol=1e-12)
        assert one.summary[law] == two.summary[law]
        assert 0.0 <= one.summary[law]["success"] <= 1.0


def test_plugin_law_through_interface(cfg: Config) -> None:
    """A law written against the documented interface only: zero torque → free rotation."""

    class Zero(BatchLaw):
        name = "zero"

        def step(self, x: Sequence[np.ndarray], xdot: Sequence[np.ndarray], k: int,
                 out: Sequence[np.ndarray]) -> None:
            for o in out:
                o[:] = 0.0

    th = Throws(np.zeros((2, 3)), np.array([[1.0, 0.0, 0.0], [0.0, -2.0, 0.0]]), np.ones((2, 3)))
    res = simulate_batch(cfg, Zero, th, duration_s=0.5)
    # Spin about one principal axis only: the Coriolis terms vanish, x = w t exactly (to RK4 rounding).
    np.testing.assert_allclose(res.x_final_rad, [[0.5, 0.0, 0.0], [0.0, -1.0, 0.0]], atol=1e-12)
    assert res.law == "zero"
    assert np.all(res.peak_torque_nm == 0.0)


def test_nan_torque_becomes_zero_and_clamp(cfg: Config) -> None:
    class Bad(BatchLaw):
        def step(self, x: Sequence[np.ndarray], xdot: Sequence[np.ndarray], k: int,
                 out: Sequence[np.ndarray]) -> None:
            out[0][:] = np.nan
            out[1][:] = 1e6
            out[2][:] = -1e6

    th = Throws(np.zeros((1, 3)), np.zeros((1, 3)), np.ones((1, 3)))
    res = simulate_batch(cfg, Bad, th, duration_s=0.01, record=True)
    assert res.u_traj_nm is not None
    lim = cfg.robot.body_torque_limit_nm
    np.testing.assert_array_equal(res.u_traj_nm[0, 0], [0.0, lim, -lim])


def test_unknown_law_and_bad_args(cfg: Config) -> None:
    th = sample_throws(2)
    with pytest.raises(ValueError, match=r"batch law: expected one of .*found 'nope'"):
        simulate_batch(cfg, "nope", th)
    with pytest.raises(ValueError, match="substeps"):
        simulate_batch(cfg, "pd", th, substeps=0)
    with pytest.raises(ValueError, match="throws"):
        sample_throws(0)
    # one plain registry, mintime included; each law registered under its own name
    assert set(BATCH_LAWS) == {"pd", "fl", "bs", "abs", "sbs", "mintime"}
    assert all(f.name == name for name, f in BATCH_LAWS.items())  # type: ignore[attr-defined]


def test_paper_ic_success_matches_scalar_final_error(cfg: Config) -> None:
    """Success of the paper IC agrees with agro sim's final error (< 1° ⇒ success)."""
    th = Throws(np.radians([[-22.5, 22.5, 0.0]]), np.zeros((1, 3)), np.ones((1, 3)))
    for law in ("fl", "bs"):
        ref = simulate(cfg, law)
        final = ref.summary(False)["final_error_deg"]
        assert isinstance(final, float)
        assert bool(success_mask(simulate_batch(cfg, law, th).x_final_rad)[0]) == (final <= 1.0)
