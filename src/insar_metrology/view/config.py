"""The view's settings, one home for their defaults (the ``visualizer`` node declares them as ``view.*``)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from insar_metrology.core.configtools import ConfigError, spec

__all__ = ['ViewConfig', 'ViewError', 'DEFAULT_PORT', 'add_view_arguments', 'view_config',
           'check_mcap_path']

DEFAULT_PORT = 8765            # Foxglove's default WebSocket port


class ViewError(ConfigError):
    """The view cannot serve: foxglove-sdk is not installed, the port is taken, the host is not this
    machine's, the MCAP file cannot be written.  A :class:`ConfigError`: the commands print it and exit 2."""


@dataclass(frozen=True)
class ViewConfig:
    """What the live view serves and how much of it."""

    host: str = spec('127.0.0.1', read_only=True,
                     doc='address the Foxglove WebSocket server binds to (localhost only by default)')
    port: int = spec(DEFAULT_PORT, range=(0, 65535), read_only=True,
                     doc='TCP port of the Foxglove WebSocket server; 0: any free port')
    mcap: str = spec('', read_only=True, doc="also write the view's channels to this MCAP file; '': none")
    ellipsoid_k: float = spec(1000.0, unit='1', range=(1.0, 1e9), read_only=True,
                              doc='k: the position covariance is drawn as the k-sigma ellipsoid '
                                  '(semi-axes k sigma; 1000: 1 mm of sigma shows as 1 m)')
    rate_hz: float = spec(30.0, unit='Hz', range=(0.0, 1000.0), lo_open=True, read_only=True,
                          doc='at most this many updates of the frames, the scene and the errors '
                              'per second of wall time (the accelerated graph estimates ~1000 per '
                              'second); every NIS and every diagnostics message is sent')


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    """``--view``, ``--view-port PORT``, ``--view-mcap FILE``: the options of ``run`` and ``replay``."""
    p.add_argument('--view', action='store_true',
                   help=f'serve the live Foxglove view (WebSocket on localhost:{DEFAULT_PORT}; needs the '
                        "'view' extra; README, \"Live view\")")
    p.add_argument('--view-port', type=int, metavar='PORT',
                   help=f'port of the view (default {DEFAULT_PORT}; 0: any free port); implies --view')
    p.add_argument('--view-mcap', metavar='FILE',
                   help="also write the view's channels to this MCAP file; implies --view")


def view_config(args: argparse.Namespace) -> ViewConfig | None:
    """The view of :func:`add_view_arguments`' options, or None (``--view-port`` and ``--view-mcap``
    imply ``--view``)."""
    if not (args.view or args.view_port is not None or args.view_mcap):
        return None
    from insar_metrology.core.configtools import from_mapping

    if args.view_mcap:
        check_mcap_path(args.view_mcap)
    values = {'mcap': args.view_mcap or ''}
    if args.view_port is not None:
        values['port'] = args.view_port
    return from_mapping(ViewConfig, values, source='--view-port/--view-mcap')


def check_mcap_path(value: str) -> None:
    """
    ``--view-mcap FILE`` before anything runs: not an existing directory, its parent an existing
    directory (an existing file is overwritten, as the view's writer does).  :raises ViewError:
    naming ``--view-mcap``.
    """
    path = Path(value)
    if path.is_dir():
        raise ViewError(f'--view-mcap {value}: is a directory (the view is written to a file); nothing was run')
    if not path.parent.is_dir():
        raise ViewError(f'--view-mcap {value}: {path.parent} is not an existing directory; nothing was run')
