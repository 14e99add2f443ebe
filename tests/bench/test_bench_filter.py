"""
``bench filter``: the filterpy comparison times the same 16-state, 9-measurement model (the two
filters end on the same state), and the figures come out (no timing is asserted: the machine is
shared; the ratios are for the report).
"""

import math

import numpy as np
import pytest

from insar_metrology.bench.filter import simulate_loop, single_step_figures
from insar_metrology.core.config import load_scenario
from insar_metrology.core.resources import config_path


@pytest.fixture(scope='module')
def cfg():
    return load_scenario(config_path('paper_a.yaml'))


def test_filterpy_filters_the_same_model_to_rounding(cfg):
    pytest.importorskip('filterpy')
    r = single_step_figures(cfg, blocks=3, block_steps=100)
    assert r['gate_rejections'] == 0                  # (else the two states part ways)
    assert r['state_agreement_rel'] <= 1e-9
    for name in ('set', 'calls', 'filterpy'):
        assert math.isfinite(r[f'{name}_us_median']) and 0.0 < r[f'{name}_us_min'] <= r[f'{name}_us_median']
    assert r['set_over_filterpy'] > 0.0 and r['calls_over_filterpy'] > 0.0


def test_the_per_run_loop_is_the_estimator_on_the_linear_model(cfg):
    a = simulate_loop(cfg, runs=2, steps=30, seed=4)
    b = simulate_loop(cfg, runs=2, steps=30, seed=4)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (2, 16) and np.all(np.isfinite(a)) and np.any(a != 0.0)
