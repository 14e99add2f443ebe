"""
Issue #7, isolation and security (cases 17-18): localhost-only discovery and a private domain
for ``scripts/run`` and the tests; refusal to start when DDS-Security is requested but absent.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from robust_harness import PAPER_A, REPO

pytestmark = pytest.mark.ros


# ------------------------------------------------------------------------------ case 17
def test_scripts_use_localhost_discovery_and_a_private_domain():
    """``scripts/run`` and ``scripts/test`` source ``_setup_env.sh``; it and ``scripts/run`` set both."""
    setup = (REPO / 'scripts' / '_setup_env.sh').read_text()
    run = (REPO / 'scripts' / 'run').read_text()
    test = (REPO / 'scripts' / 'test').read_text()
    assert 'export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"' in setup
    for script in (run, test):
        assert 'source "$(dirname "$0")/_setup_env.sh"' in script
    assert 'export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( $$ % 100 + 1 ))}"' in run
    # the environment line of scripts/run, evaluated by bash (without the install step)
    out = subprocess.run(['bash', '-c', 'unset ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE; '
                          + next(l for l in setup.splitlines() if 'ROS_AUTOMATIC_DISCOVERY_RANGE' in l) + '; '
                          + next(l for l in run.splitlines() if l.startswith('export ROS_DOMAIN_ID')) + '; '
                          'echo $ROS_AUTOMATIC_DISCOVERY_RANGE $ROS_DOMAIN_ID'],
                         capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == 'LOCALHOST' and 1 <= int(out[1]) <= 100


def test_tests_run_in_a_private_localhost_domain():
    """This run's domain is 1 + pid % 101 (set before rclpy.init), discovery is localhost-only, and it isolates."""
    import rclpy
    from geometry_msgs.msg import PointStamped
    from rclpy.node import Node

    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert os.environ['ROS_DOMAIN_ID'] == str(1 + os.getpid() % 101)
    ours, other = rclpy.Context(), rclpy.Context()
    rclpy.init(context=ours, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    other_domain = (int(os.environ['ROS_DOMAIN_ID']) + 50) % 101 + 1
    rclpy.init(context=other, domain_id=other_domain, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        assert ours.get_domain_id() == 1 + os.getpid() % 101 and other.get_domain_id() == other_domain
        a = Node('isolation_a', context=ours)
        b = Node('isolation_b', context=other)
        c = Node('isolation_c', context=ours)
        pub = a.create_publisher(PointStamped, 'isolation_probe', 10)
        b.create_subscription(PointStamped, 'isolation_probe', lambda m: None, 10)
        c.create_subscription(PointStamped, 'isolation_probe', lambda m: None, 10)
        import time
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and pub.get_subscription_count() < 1:
            time.sleep(0.05)
        time.sleep(0.5)                        # time for the other domain to (not) show up
        assert pub.get_subscription_count() == 1          # c only: b is in another domain
        for n in (a, b, c):
            n.destroy_node()
    finally:
        rclpy.try_shutdown(context=ours)
        rclpy.try_shutdown(context=other)


# ------------------------------------------------------------------------------ case 18
def test_security_request_is_refused_with_a_clear_message(monkeypatch, capsys):
    from insar_metrology.graph.launch import run_graph
    from insar_metrology.nodes.common import SecurityError, check_security, run_node
    from insar_metrology.nodes.estimator import EstimatorNode

    for value in ('true', 'TRUE', ' True '):
        with pytest.raises(SecurityError, match='built without DDS-Security'):
            check_security({'ROS_SECURITY_ENABLE': value})
    for value in ('', 'false', '0'):
        check_security({'ROS_SECURITY_ENABLE': value})
    monkeypatch.setenv('ROS_SECURITY_ENABLE', 'true')
    assert run_node(EstimatorNode, 'estimator', ['estimator']) == 3
    err = capsys.readouterr().err
    assert 'estimator: error: ROS_SECURITY_ENABLE=true' in err and 'Refusing to start unsecured' in err
    with pytest.raises(SecurityError):
        run_graph(str(PAPER_A), duration=1.0)


def test_a_node_process_refuses_to_start_unsecured():
    env = {**os.environ, 'PYTHONPATH': str(REPO / 'src'), 'ROS_SECURITY_ENABLE': 'true'}
    proc = subprocess.run([sys.executable, '-m', 'insar_metrology.nodes.estimator'], env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3, proc.stderr
    assert 'DDS-Security' in proc.stderr and 'Refusing to start unsecured' in proc.stderr
