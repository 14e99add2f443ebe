"""``insar-metrology bag ...`` sub-commands (wired into ``insar_metrology.cli``)."""

from __future__ import annotations

import argparse
import json
import sys

from insar_metrology.bag.errors import BagError
from insar_metrology.core.configtools import SubParsers

__all__ = ['add_bag_commands']


def _verify(args: argparse.Namespace) -> int:
    from insar_metrology.bag.verify import verify_bag

    try:
        report = verify_bag(args.dir)
    except (BagError, OSError) as err:
        print(f'insar-metrology bag verify: error: {err}', file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({
            'path': str(report.path), 'storage': report.storage, 'ok': report.ok, 'closed': report.closed,
            'message_count': report.messages, 'problems': report.all_problems(),
            'segments': [{'path': f.path.name, 'ok': f.ok, 'message_count': f.messages,
                          'chunks': len(f.chunks), 'notes': f.notes,
                          'damaged_chunks': [{'offset': c.offset, 'length': c.length,
                                              'topics': list(c.topics), 'problem': c.problem}
                                             for c in f.bad_chunks]} for f in report.files],
        }, indent=2))
    else:
        print(report.table())
    if not report.ok:
        hint = f'; {report.unclosed_hint}' if report.unclosed and report.unclosed_hint else ''
        print(f'insar-metrology bag verify: error: {report.first_problem()}{hint}', file=sys.stderr)
        return 1
    return 0


def _salvage(args: argparse.Namespace) -> int:
    from insar_metrology.bag.salvage import salvage

    try:
        report = salvage(args.dir, force=args.force)
    except (BagError, OSError) as err:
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
            'notes': report.notes,
            'kept': report.kept,                            # what this salvage kept in _damaged/
            'metadata_rewritten': report.metadata_rewritten,
        }, indent=2))
    else:
        print(report.table())
    return 0


def add_bag_commands(subparsers: SubParsers) -> None:
    """Register ``bag`` and its sub-commands on the top-level parser's ``subparsers``."""
    bag = subparsers.add_parser('bag', help='rosbag2 recordings: verify, salvage',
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
    p = sub.add_parser('verify', help='check a bag without changing it (exit 0: intact)',
                       description='Check every segment of a bag (MCAP framing and chunk, '
                                   'data-section and summary CRCs; sqlite3 integrity_check) and '
                                   'metadata.yaml against them, and that the recorder closed the bag. '
                                   'Changes nothing. Exit 0: intact; 1: damaged, or not closed (the '
                                   'first problem on stderr); 2: not a bag.')
    p.add_argument('dir', metavar='DIR', help='the bag directory')
    p.add_argument('--json', action='store_true', help='print the report as JSON')
    p.set_defaults(func=_verify)
