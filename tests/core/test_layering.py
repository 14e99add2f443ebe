"""The core and the budget import no ROS (hapsira-style layering contract)."""

import subprocess
import sys


def _modules_after_import(module: str) -> set[str]:
    code = (f'import sys, importlib, pkgutil; import {module} as m\n'
            'for info in pkgutil.walk_packages(m.__path__, m.__name__ + "."):\n'
            '    importlib.import_module(info.name)\n'
            'print("\\n".join(sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], check=True, capture_output=True, text=True)
    return set(out.stdout.split())


def test_core_imports_no_ros():
    mods = _modules_after_import('insar_metrology.core')
    assert 'insar_metrology.core.frames' in mods
    ros = sorted(m for m in mods if m.split('.')[0] in {'rclpy', 'geometry_msgs', 'std_msgs',
                                                         'builtin_interfaces', 'rosidl_runtime_py'})
    assert ros == []


def test_budget_imports_no_ros():
    mods = _modules_after_import('insar_metrology.budget')
    assert 'rclpy' not in mods
