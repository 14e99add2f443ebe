"""``insar-metrology bag ...`` sub-commands (wired into ``insar_metrology.cli``)."""

from __future__ import annotations

import argparse
import json
import sys

from insar_metrology.bag.errors import BagError
from insar_metrology.core.configtools import SubParsers

__all__ = ['add_bag_commands']


def _salvage(args: argparse.Namespace) -> int:
    from insar_metrology.bag.salvage import salvage

    try:
        report = salvage(args.dir, force=args.force)
    except BagError as err:
        print(f'insar-metrology bag salvage: error: {err}', file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({
            'path': str(report.path),
            'storage': report.storage,
            'message_count': report.message_count,
            'segments': [{'path': s.path, 'message_count': s.message_count,
                          'start_ns': s.start_ns, 'end_ns': s.end_ns,
                          'topic_counts': dict(s.topic_counts)} for s in report.segments],
            'recovered': [vars(r) for r in report.recovered],
        }, indent=2))
    else:
        print(report.table())
    return 0


def add_bag_commands(subparsers: SubParsers) -> None:
    """Register ``bag`` and its sub-commands on the top-level parser's ``subparsers``."""
    bag = subparsers.add_parser('bag', help='rosbag2 recordings: salvage',
                                description='Work with the recorder\'s rosbag2 bags.')
    sub = bag.add_subparsers(dest='bag_command', required=True)
    p = sub.add_parser('salvage', help='recover an unclosed recording (after SIGKILL)',
                       description='Recover the readable prefix of the open segment of a '
                                   'recording whose process died, and rewrite metadata.yaml '
                                   'from the segment files.')
    p.add_argument('dir', metavar='DIR', help='the bag directory (the recorder\'s output)')
    p.add_argument('--force', action='store_true',
                   help='salvage even if _open/LOCK names a live process')
    p.add_argument('--json', action='store_true', help='print the report as JSON')
    p.set_defaults(func=_salvage)
