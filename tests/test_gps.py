"""The simulated low-accuracy GPS: error spread, slow drift, accuracy fields, coordinates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_mock.gps import GpsModel, enu_to_geodetic, geodetic_to_enu
from sitl_mock.world import World

ORIGIN = (47.397742, 8.545594, 488.0)


def test_horizontal_error_spread_matches_the_noise_setting_over_time() -> None:
    gps = GpsModel(1500, noise_m=1.5, seed=2, common=0.0)
    for _ in range(3):
        err = gps.error
        assert err[:, 0].std() == pytest.approx(1.5, rel=0.2)
        assert err[:, 1].std() == pytest.approx(1.5, rel=0.2)
        assert abs(err[:, :2].mean()) < 0.2
        for _ in range(300):  # 60 s between looks
            gps.step(0.2)


def test_reported_accuracy_matches_the_actual_error() -> None:
    gps = GpsModel(2000, noise_m=0.8, seed=3, common=0.0)
    radial_rms = float(np.sqrt((gps.error[:, :2] ** 2).sum(axis=1).mean()))
    assert gps.eph_m == pytest.approx(radial_rms, rel=0.1)
    assert gps.epv_m == pytest.approx(float(gps.error[:, 2].std()), rel=0.1)
    assert gps.epv_m < gps.eph_m  # baro-aided altitude is the better axis


def test_bias_drifts_slowly_and_decorrelates_over_minutes() -> None:
    gps = GpsModel(800, noise_m=1.0, seed=4, common=0.0)
    dt = 0.2
    start = gps.error[:, 0].copy()
    for _ in range(int(1.0 / dt)):
        gps.step(dt)
    after_1s = gps.error[:, 0].copy()
    for _ in range(int(9.0 / dt)):
        gps.step(dt)
    after_10s = gps.error[:, 0].copy()
    for _ in range(int(590.0 / dt)):
        gps.step(dt)
    after_10min = gps.error[:, 0].copy()
    assert np.std(after_1s - start) < 0.1  # centimetres per second, not metres
    assert np.corrcoef(start, after_10s)[0, 1] > 0.9
    assert np.corrcoef(start, after_10min)[0, 1] < 0.5  # time constant of minutes


def test_nearby_vehicles_share_most_of_their_error_by_default() -> None:
    # Each vehicle's error still has the set spread (looked at over many seeds) ...
    alone = np.array([GpsModel(2, noise_m=1.0, seed=s).error for s in range(600)])
    assert alone[:, 0, 0].std() == pytest.approx(1.0, rel=0.12)
    assert alone[:, 0, 1].std() == pytest.approx(1.0, rel=0.12)
    # ... while two vehicles differ by sqrt(2 * (1 - common)) sigma per axis, not sqrt(2) sigma.
    apart = alone[:, 0, :2] - alone[:, 1, :2]
    assert apart.std(axis=0) == pytest.approx([math.sqrt(0.5)] * 2, rel=0.12)
    independent = np.array([GpsModel(2, noise_m=1.0, seed=s, common=0.0).error for s in range(600)])
    assert (independent[:, 0, :2] - independent[:, 1, :2]).std() == pytest.approx(
        math.sqrt(2), rel=0.12
    )


def test_the_shared_error_drifts_too_and_the_velocity_error_follows_it() -> None:
    gps = GpsModel(50, noise_m=1.0, seed=8, common=1.0)  # everything shared: one error for all
    start = gps.error[0].copy()
    for _ in range(int(120 / 0.2)):
        gps.step(0.2)
        assert np.allclose(gps.error[:, :2], gps.error[0, :2], atol=0.1)  # white: 1 cm std
        assert np.allclose(gps.error_rate, gps.error_rate[0])
    assert 0.05 < float(np.linalg.norm(gps.error[0] - start)) < 3.0


def test_reported_velocity_error_is_the_drift_rate() -> None:
    gps = GpsModel(500, noise_m=1.0, seed=5)
    before = gps.error - 0.0
    rate = gps.error_rate.copy()
    gps.step(0.01)
    # Over 10 ms the white part does not change (5 Hz fixes), so the change is the drift.
    assert np.allclose((gps.error - before) / 0.01, rate, atol=0.01)
    assert 0.005 < float(np.abs(rate[:, 0]).mean()) < 0.1


def test_zero_noise_is_the_truth() -> None:
    gps = GpsModel(10, noise_m=0.0, seed=6)
    for _ in range(100):
        gps.step(0.1)
    assert not gps.error.any() and not gps.heading_bias.any()
    world = World(3, gps_noise_m=0.0)
    est, truth = world.estimate(2), world.truth(2)
    assert (est.x, est.y, est.z, est.yaw) == (truth.x, truth.y, truth.z, truth.yaw)


def test_each_vehicle_has_its_own_seeded_noise_whatever_the_fleet_size() -> None:
    small, large = GpsModel(3, noise_m=1.0, seed=9), GpsModel(50, noise_m=1.0, seed=9)
    other_seed = GpsModel(3, noise_m=1.0, seed=10)
    for _ in range(20):
        small.step(0.1)
        large.step(0.1)
        other_seed.step(0.1)
    assert np.array_equal(small.error, large.error[:3])
    assert not np.allclose(small.error, other_seed.error)
    assert len({tuple(row) for row in small.error.round(6)}) == 3


def test_world_estimate_is_truth_plus_gps_error_with_consistent_lat_lon() -> None:
    world = World(400, gps_noise_m=0.5, gps_common=0.0, wind=False, seed=1)
    errors = np.array(
        [
            (world.estimate(v).x - world.truth(v).x, world.estimate(v).y - world.truth(v).y)
            for v in world.module_ids()
        ]
    )
    assert errors.std(axis=0) == pytest.approx([0.5, 0.5], rel=0.2)
    est = world.estimate(7)
    assert (est.lat_deg, est.lon_deg, est.alt_m) == pytest.approx(
        enu_to_geodetic(est.x, est.y, est.z, world.origin), abs=1e-12
    )
    assert est.fix_type == 3 and 9 <= est.satellites <= 16
    assert est.eph_m == pytest.approx(0.5 * math.sqrt(2), rel=0.01)


def test_lat_lon_round_trip_and_scale() -> None:
    rng = np.random.default_rng(0)
    for x, y, z in rng.uniform(-1000, 1000, (50, 3)):
        back = geodetic_to_enu(*enu_to_geodetic(x, y, z, ORIGIN), ORIGIN)
        assert back == pytest.approx((x, y, z), abs=1e-6)
    lat, lon, alt = enu_to_geodetic(0.0, 1000.0, 0.0, ORIGIN)
    assert (lat - ORIGIN[0]) * 111_200 == pytest.approx(1000.0, rel=0.005)  # ~111.2 km/deg
    lat, lon, alt = enu_to_geodetic(1000.0, 0.0, 5.0, ORIGIN)
    east_m_per_deg = 111_320 * math.cos(math.radians(ORIGIN[0]))
    assert (lon - ORIGIN[1]) * east_m_per_deg == pytest.approx(1000.0, rel=0.005)
    assert alt == ORIGIN[2] + 5.0


def test_negative_noise_is_rejected() -> None:
    with pytest.raises(ValueError, match="GPS noise"):
        GpsModel(2, noise_m=-1.0)
    with pytest.raises(ValueError, match="shared fraction"):
        GpsModel(2, noise_m=1.0, common=1.5)
