"""
ROS parameters declared from the scenario dataclasses (``insar_metrology.nodes.params``): a
parameters file gives the same scenario as the YAML loader; a bad value stops a node with a
message naming the parameter (in process: ``ParameterError``; as a process: exit code 2); the few
run-time tunables are validated by the same rules through the real parameter services.
"""

from __future__ import annotations

import math
import signal
import sys

import pytest
from scipy import stats

pytestmark = pytest.mark.ros

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402

from insar_metrology.core.config import load_scenario  # noqa: E402
from insar_metrology.core.configtools import ConfigError  # noqa: E402
from insar_metrology.nodes.camera import CameraNode  # noqa: E402
from insar_metrology.nodes.estimator import EstimatorNode  # noqa: E402
from insar_metrology.nodes.params import RUNTIME_TUNABLE, ParameterError  # noqa: E402


@pytest.fixture
def node_context(ros):
    """A Context initialised with ``--ros-args --params-file config/paper_a.yaml``; nodes to destroy."""
    ctx = ros.init_context(['--ros-args', '--params-file', str(ros.paper_a)])
    nodes = []
    yield ctx, nodes
    for n in nodes:
        n.destroy_node()
    rclpy.try_shutdown(context=ctx)


# ------------------------------------------------------------------------- parameters file
def test_params_file_gives_the_yaml_scenario(ros):
    """The estimator reads ``/**`` and ``estimator:``; the camera only ``/**``."""
    ctx = ros.init_context(['--ros-args', '--params-file', str(ros.srtm)])
    nodes = []
    try:
        est = EstimatorNode(context=ctx)
        cam = CameraNode(context=ctx)
        nodes += [est, cam]
        expected = load_scenario(ros.srtm)
        assert expected.filter.kind == 'ekf'                    # from the estimator block
        assert est.cfg == expected
        assert cam.cfg.filter.kind == 'kf'                      # the dataclass default
        assert cam.cfg.camera == expected.camera and cam.cfg.geometry == expected.geometry
        assert cam.cfg.camera.centroid_sigma_m == 1.94e-6 and cam.cfg.simulation.seed == 2000
        assert est.get_parameter('geometry.m_ics_m').value == [0.0, 60.0, 0.0]
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)


# ------------------------------------------------------------------------- bad values, in process
@pytest.mark.parametrize('override, match', [
    (Parameter('camera.rate_hz', value=-1.0), r'camera\.rate_hz: invalid value.*out of range'),
    (Parameter('camera.rate_hz', value=0.0), r'camera\.rate_hz.*out of range'),     # open bound
    (Parameter('camera.rate_hz', value=math.nan), r'camera\.rate_hz'),
    (Parameter('camera.rate_hz', value='fast'), r"camera\.rate_hz: wrong type.*'STRING'"),
    (Parameter('camera.rate_hzz', value=20.0), r'camera\.rate_hzz: unknown parameter'),
    (Parameter('filter.kind', value='ukf'), r"filter\.kind: 'ukf' is not one of \['kf', 'ekf'\]"),
    (Parameter('geometry.m_ics_m', value=[0.0, 60.0]), r'geometry\.m_ics_m: expected 3 elements'),
    (Parameter('simulation.duration_s', value=10.0), r'simulation\.settle_s: 20\.0 must be below '
                                                     r'simulation\.duration_s 10\.0'),
])
def test_bad_parameter_raises_parameter_error_naming_it(node_context, override, match):
    ctx, _ = node_context
    with pytest.raises(ParameterError, match=match) as err:
        CameraNode(context=ctx, parameter_overrides=[override])
    assert isinstance(err.value, ConfigError)
    assert str(err.value).startswith('parameter: ')


# ------------------------------------------------------------------------- bad values, as a process
@pytest.mark.parametrize('line, match', [
    ('rate_hz: -1.0', 'camera: error: parameter: camera.rate_hz: invalid value'),
    ('rate_hzz: 20.0', 'camera: error: parameter: camera.rate_hzz: unknown parameter'),
    ('rate_hz: fast', 'camera: error: parameter: camera.rate_hz: wrong type'),
], ids=['out_of_range', 'typo_key', 'wrong_type'])
def test_bad_params_file_stops_node_with_exit_code_2(procs, tmp_path, line, match):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(f'/**:\n  ros__parameters:\n    camera:\n      {line}\n')
    p = procs([sys.executable, '-m', 'insar_metrology.nodes.camera', '--ros-args', '--params-file', bad],
              'camera')
    assert p.popen.wait(timeout=60) == 2, p.report()
    assert match in p.stderr, p.report()
    assert 'Traceback' not in p.stderr, p.report()


@pytest.mark.parametrize('ns', ['/', '/side1'])
def test_the_estimator_block_reaches_a_namespaced_estimator(procs, ns):
    """
    srtm's per-node block (``/**/estimator:``, rcl's wildcard) selects the EKF for an estimator in
    any namespace: written ``estimator:`` it matched ``/estimator`` only, and ``-r __ns:=/side1``
    silently ran the KF.
    """
    from pathlib import Path

    srtm = Path(__file__).resolve().parents[2] / 'config' / 'srtm.yaml'
    assert load_scenario(srtm).filter.kind == 'ekf'
    p = procs([sys.executable, '-m', 'insar_metrology.nodes.estimator', '--ros-args', '--params-file', srtm,
               '-r', f'__ns:={ns}'], 'estimator')
    assert p.wait_output('scenario srtm: ekf on the', 60.0), p.report()
    rc, _ = p.stop(signal.SIGINT, timeout_s=15.0)
    assert rc == 0 and 'Traceback' not in p.stderr, p.report()


# ------------------------------------------------------------------------- run time
def call(executor, future, timeout_s: float = 10.0):
    executor.spin_until_future_complete(future, timeout_sec=timeout_s)
    assert future.done(), 'parameter service did not answer'
    return future.result()


def test_runtime_parameter_changes_are_validated(node_context):
    """Through the parameter services, as ``ros2 param set`` / ``describe`` would use them."""
    ctx, nodes = node_context
    est = EstimatorNode(context=ctx)
    client_node = Node('param_client', context=ctx)
    nodes += [est, client_node]
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(est)
    executor.add_node(client_node)
    client = AsyncParameterClient(client_node, 'estimator')
    assert client.wait_for_services(timeout_sec=10.0)

    def set_one(name, value):
        [res] = call(executor, client.set_parameters([Parameter(name, value=value)])).results
        return res

    assert est.cfg.filter.gate_probability == 0.9999
    # outside the ROS range [0.5, 1.0 - 1 ulp]: refused by rclpy, naming it
    res = set_one('filter.gate_probability', 1.5)
    assert not res.successful and 'filter.gate_probability' in res.reason, res.reason
    # on the open bound (within rclpy's 1e-6 edge tolerance): refused by the same rule as a file
    res = set_one('filter.gate_probability', 1.0)
    assert not res.successful and 'filter.gate_probability' in res.reason and 'out of range' in res.reason, \
        res.reason
    assert est.cfg.filter.gate_probability == 0.9999
    assert est.est.model.gate.probability == 0.9999
    # a valid value is accepted and applied to the running filter's gate
    res = set_one('filter.gate_probability', 0.999)
    assert res.successful, res.reason
    assert est.cfg.filter.gate_probability == 0.999
    assert est.est.model.gate.probability == 0.999
    assert est.est.model.gate.threshold(9) == pytest.approx(stats.chi2.ppf(0.999, 9), rel=1e-12)
    [value] = call(executor, client.get_parameters(['filter.gate_probability'])).values
    assert value.double_value == 0.999
    # a choice is validated too
    res = set_one('filter.lockout_action', 'explode')
    assert not res.successful and 'filter.lockout_action' in res.reason, res.reason
    res = set_one('filter.lockout_action', 'reinit')
    assert res.successful and est.cfg.filter.lockout_action == 'reinit'
    # everything but the tunables is read-only
    res = set_one('camera.rate_hz', 10.0)
    assert not res.successful and 'camera.rate_hz' in res.reason and 'read-only' in res.reason, res.reason
    assert est.cfg.camera.rate_hz == 20.0
    # describe: unit in the description, the range, read-only flags (what `ros2 param describe` shows)
    names = ['camera.rate_hz', 'filter.gate_probability', 'filter.kind']
    rate, gate, kind = call(executor, client.describe_parameters(names)).descriptors
    assert rate.description.endswith('[Hz]; range (0.0, 10000.0]') and rate.read_only
    assert (rate.floating_point_range[0].from_value, rate.floating_point_range[0].to_value) == (
        math.nextafter(0.0, 1.0), 10000.0)
    assert not gate.read_only and gate.floating_point_range[0].to_value == math.nextafter(1.0, 0.0)
    assert gate.description.endswith('; range [0.5, 1.0)')
    assert kind.read_only and "['kf', 'ekf']" in kind.additional_constraints
    executor.shutdown(timeout_sec=1.0)


def test_runtime_tunables_are_filter_settings():
    assert RUNTIME_TUNABLE == {'filter.gate_probability', 'filter.gate_enabled', 'filter.lockout_count',
                               'filter.lockout_action', 'filter.lockout_widen'}


def test_the_estimator_diagnostics_keys_are_the_documented_ones(node_context):
    """msgs_spec/topics.md's list of the estimator's ``status[0].values`` keys = what the node publishes."""
    import re
    from pathlib import Path
    ctx, nodes = node_context
    est = EstimatorNode(context=ctx)
    nodes.append(est)
    text = (Path(__file__).resolve().parents[2] / 'msgs_spec' / 'topics.md').read_text()
    block = text[text.index('status[0].values       key/value strings:'):]
    block = block[:block.index('\nstatus[0].values', 1)]
    documented = set(re.findall(r'[a-z][a-z0-9_]*', block.split('key/value strings:', 1)[1]))
    published = set(est.diagnostics_values()) | {'fused_sets'}          # (fused_sets: added at publication)
    assert documented == published, (documented - published, published - documented)


def test_an_incompatible_qos_is_named_by_its_policy_with_what_the_node_requests(ros):
    """
    Regression: a best-effort publisher was told 'policy id RMW_QOS_POLICY_RELIABILITY ... the
    sensors must offer a deadline of at most 0.125 s', the deadline advice whatever the policy.
    """
    from rclpy.qos import QoSPolicyKind

    from insar_metrology.core.configtools import replace_path
    from insar_metrology.nodes.estimator import incompatible_qos_text

    cfg = replace_path(load_scenario(ros.paper_a), 'graph.clock', 'realtime')
    assert incompatible_qos_text('/laser/reflector', QoSPolicyKind.RELIABILITY, cfg, 'laser') == (
        '/laser/reflector: a publisher offers an incompatible QoS (RELIABILITY); no messages will arrive '
        'from it. this node requests reliable delivery: the sensors must offer RELIABLE (nodes.common.sensor_qos)')
    deadline = incompatible_qos_text('/laser/reflector', QoSPolicyKind.DEADLINE, cfg, 'laser')
    assert deadline.endswith('with graph.deadline_periods = 2.5 the sensors must offer a deadline of at most '
                             '0.125 s (nodes.common.sensor_qos)'), deadline
    assert '(DURABILITY)' in incompatible_qos_text('/camera/led1', QoSPolicyKind.DURABILITY, cfg, 'camera')
