"""The budget commands through a parser built as ``insar_metrology.cli`` builds it (shared by the tests)."""

from __future__ import annotations

import argparse

from insar_metrology.cli.budget import add_bench_budget, add_budget_commands


def run(argv: list[str], capsys) -> tuple[int, object]:
    """Parse ``argv`` (``['budget', ...]`` or ``['bench', 'budget', ...]``), run it; ``(exit code, captured output)``."""
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest='command', required=True)
    add_budget_commands(sub)
    add_bench_budget(sub.add_parser('bench').add_subparsers(dest='bench', required=True))
    args = p.parse_args(argv)
    rc = args.func(args)
    return rc, capsys.readouterr()
