"""The drift test alone (twin.drift): a stream its noise model explains raises no alarm, and one
where a wire moves 20 % faster than predicted is found within 50 steps, naming that wire."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin.drift import ALPHA, DriftTest, WireDriftTest

CAMERA = np.array([(0.5e-6) ** 2, (0.5e-6) ** 2, math.radians(3.0) ** 2])  # 0.5 um, 3 degrees
STEP = np.array([1.6e-16, 1.6e-16, 4e-5])  # Brownian increments of one 0.1 s step of a 15 um wire in oil


def _innovations(rng, steps: int, n: int, velocity_m: float, drift: dict[int, tuple[int, float]] | None = None,
                 dropout: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """What a shadow sees: measured poses of wires moving at velocity_m per step along x through a
    camera, minus its prediction from the pose before (the model's velocity); drift {wire: (from
    step, factor)} makes a wire move that much faster from that step on."""
    true = np.zeros((steps + 1, n, 3))
    v = np.full((steps, n), velocity_m)
    for wire, (start, factor) in (drift or {}).items():
        v[start:, wire] *= factor
    true[1:, :, 0] = np.cumsum(v, axis=0)
    true[1:] += np.cumsum(np.sqrt(STEP) * rng.standard_normal((steps, n, 3)), axis=0)
    seen = true + np.sqrt(CAMERA) * rng.standard_normal(true.shape)
    detected = rng.random((steps + 1, n)) >= dropout
    r = seen[1:] - seen[:-1]
    r[:, :, 0] -= velocity_m
    return r, detected[1:] & detected[:-1]


def _run(test: DriftTest, r: np.ndarray, valid: np.ndarray) -> list[tuple[int, int]]:
    alarms = []
    for step in range(len(r)):
        alarms += [(step, v.wire) for v in test.add(step, r[step], valid[step]) if v.alarm]
    return alarms


@pytest.mark.parametrize("seed", range(3))
def test_a_matched_stream_raises_no_alarm_in_5000_steps(seed):
    rng = np.random.default_rng(seed)
    r, valid = _innovations(rng, 5000, 4, velocity_m=1e-6, dropout=0.02)
    assert _run(DriftTest(CAMERA, np.tile(STEP, (4, 1))), r, valid) == []


def test_the_spread_statistic_has_the_mean_its_threshold_assumes():
    """The spread's scaled chi-square is matched to the stream's correlated innovations: averaged
    over many windows the statistic is 3 per innovation, and it passes a lenient threshold about as
    often as that threshold's probability says (a test that trips if the correlation were ignored)."""
    rng = np.random.default_rng(7)
    r, _ = _innovations(rng, 20000, 1, velocity_m=0.0)
    lenient = WireDriftTest(0, CAMERA, STEP, alpha=0.02)
    spreads, over = [], 0
    for step in range(len(r)):
        v = lenient.add(step, r[step, 0])
        if v is not None:
            spreads.append(v.spread)
            over += v.spread > v.spread_threshold
    assert np.mean(spreads) == pytest.approx(3 * lenient.window, rel=0.03)
    assert 0.002 < over / len(spreads) < 0.03


def test_a_20_percent_faster_wire_is_found_within_50_steps_and_named():
    rng = np.random.default_rng(11)
    # 10 um/s at 10 steps/s: a wire on its way to a target
    r, valid = _innovations(rng, 600, 3, velocity_m=1e-6, drift={1: (400, 1.2)}, dropout=0.02)
    alarms = _run(DriftTest(CAMERA, np.tile(STEP, (3, 1))), r, valid)
    assert alarms and alarms[0][1] == 1, alarms
    assert 400 <= alarms[0][0] < 450, alarms
    assert {w for _, w in alarms} == {1}


def test_a_noisier_camera_than_the_model_says_is_found_by_the_spread():
    rng = np.random.default_rng(5)
    r, _ = _innovations(rng, 300, 1, velocity_m=0.0)
    r[150:] *= 2.0
    test = WireDriftTest(0, CAMERA, STEP)
    verdicts = [test.add(k, r[k, 0]) for k in range(len(r))]
    first = next(k for k, v in enumerate(verdicts) if v is not None and v.alarm)
    assert 150 <= first < 200
    assert verdicts[first].spread > verdicts[first].spread_threshold


def test_an_alarm_is_raised_once_per_excursion():
    test = WireDriftTest(0, CAMERA, STEP, window=5)
    bias = np.array([2e-6, 0.0, 0.0])
    alarms = [v.alarm for k in range(40) if (v := test.add(k, bias if k < 20 else np.zeros(3))) is not None]
    assert sum(alarms) == 1
    assert ALPHA < 1e-6
