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


def _run(test: DriftTest, r: np.ndarray, valid: np.ndarray, velocity_m: float) -> list[tuple[int, int]]:
    motion = np.zeros((len(test.wires), 2))
    motion[:, 0] = velocity_m
    alarms = []
    for step in range(len(r)):
        alarms += [(step, v.wire) for v in test.add(step, r[step], valid[step], motion) if v.alarm]
    return alarms


@pytest.mark.parametrize("seed", range(3))
def test_a_matched_stream_raises_no_alarm_in_5000_steps(seed):
    rng = np.random.default_rng(seed)
    r, valid = _innovations(rng, 5000, 4, velocity_m=1e-6, dropout=0.02)
    assert _run(DriftTest(CAMERA, np.tile(STEP, (4, 1))), r, valid, 1e-6) == []


def test_the_statistics_pass_their_thresholds_as_often_as_their_probability_says():
    """The spread's scaled chi-square and the gain's generalised least squares are matched to the
    stream's correlated innovations: averaged over many windows the spread is 3 per innovation, and
    each statistic passes a lenient threshold about as often as that threshold's probability says
    (a test that trips if the correlation were ignored)."""
    rng = np.random.default_rng(7)
    r, _ = _innovations(rng, 20000, 1, velocity_m=5e-7)
    lenient = WireDriftTest(0, CAMERA, STEP, alpha=0.06)  # 0.02 per statistic
    spreads, over = [], {"gain": 0, "spread": 0}
    for step in range(len(r)):
        v = lenient.add(step, r[step, 0], (5e-7, 0.0))
        if v is not None:
            spreads.append(v.values["spread"])
            for k in over:
                over[k] += v.values[k] > v.thresholds[k]
    assert np.mean(spreads) == pytest.approx(3 * lenient.window, rel=0.03)
    for k, n in over.items():
        assert 0.005 < n / len(spreads) < 0.04, (k, n / len(spreads))


@pytest.mark.parametrize("speed_um_s", [3.0, 10.0])
def test_a_20_percent_faster_wire_is_found_within_50_steps_and_named(speed_um_s):
    """At 10 steps/s; 3 um/s is a wire near the end of its move, 10 um/s one on its way."""
    rng = np.random.default_rng(11)
    v = speed_um_s * 1e-7
    r, valid = _innovations(rng, 600, 3, velocity_m=v, drift={1: (400, 1.2)}, dropout=0.02)
    alarms = _run(DriftTest(CAMERA, np.tile(STEP, (3, 1))), r, valid, v)
    assert alarms and alarms[0][1] == 1, alarms
    assert 400 <= alarms[0][0] < 450, alarms
    assert {w for _, w in alarms} == {1}


def test_the_gain_says_how_much_faster_the_wire_moved():
    rng = np.random.default_rng(3)
    r, _ = _innovations(rng, 50, 1, velocity_m=5e-7, drift={0: (0, 1.2)})
    test = WireDriftTest(0, CAMERA, STEP)
    verdicts = [test.add(k, r[k, 0], (5e-7, 0.0)) for k in range(50)]
    assert verdicts[-1].gain == pytest.approx(0.2, abs=0.05)
    assert "gain" in verdicts[-1].over


def test_a_noisier_camera_than_the_model_says_is_found_by_the_spread():
    rng = np.random.default_rng(5)
    r, _ = _innovations(rng, 300, 1, velocity_m=0.0)
    r[150:] *= 2.0
    test = WireDriftTest(0, CAMERA, STEP)
    verdicts = [test.add(k, r[k, 0]) for k in range(len(r))]
    first = next(k for k, v in enumerate(verdicts) if v is not None and v.alarm)
    assert 150 <= first < 200
    assert "spread" in verdicts[first].over


def test_an_alarm_is_raised_once_per_excursion():
    test = WireDriftTest(0, CAMERA, STEP, window=5)
    bias = np.array([2e-6, 0.0, 0.0])
    alarms = [v.alarm for k in range(40) if (v := test.add(k, bias if k < 20 else np.zeros(3))) is not None]
    assert sum(alarms) == 1
    assert ALPHA < 1e-6
