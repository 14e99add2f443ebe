"""Where the shipped data files are: ``<prefix>/share/insar_metrology/{config,msgs_spec}``."""

from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE = 'insar_metrology'


def share_dirs() -> list[Path]:
    """Candidate share directories: a source checkout, the ament index (AMENT_PREFIX_PATH), sys.prefix."""
    out = []
    src = Path(__file__).resolve().parents[3]
    if (src / 'setup.py').is_file() and (src / 'msgs_spec').is_dir():   # a source checkout first
        out.append(src)
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            out.append(Path(prefix) / 'share' / PACKAGE)
    out.append(Path(sys.prefix) / 'share' / PACKAGE)
    return out


def _find(sub: str, name: str) -> Path:
    for d in share_dirs():
        p = d / sub / name
        if p.is_file():
            return p
    raise FileNotFoundError(f'{sub}/{name} not found in any of: ' + ', '.join(str(d) for d in share_dirs()))


def config_path(name: str) -> Path:
    """A shipped scenario file, e.g. ``config_path('paper_a.yaml')``."""
    return _find('config', name)


def spec_path(name: str) -> Path:
    """A file of the topic contract, e.g. ``spec_path('topics.yaml')``."""
    return _find('msgs_spec', name)
