"""
The archive of a campaign (pyarrow), crash-safe by construction.

Layout of ``DIR``:

- ``campaign.yaml``: the spec (its identity, from which ``campaign rerun`` rebuilds every case),
  its sha256, the versions of the package and its dependencies, and the hosts that ran cases;
- ``cases.parquet/``: a Parquet dataset directory, one ``part-<first index>.parquet`` file per
  finished chunk, one row per case: ``index``, ``seed``, ``status``, ``reason``, ``wall_s``,
  ``host``, ``param.<key>`` (the dispersed values) and ``metric.<name>``.  ``read_cases`` (or
  ``pyarrow.dataset.dataset(DIR / 'cases.parquet')``) reads it as one table;
- ``series/case-<index>.parquet``: the full time series of the retained cases (long format,
  one row per step and run).

Every file is written to a temporary name, fsynced, then renamed over (``os.replace``) and the
directory fsynced: a killed run leaves whole files or none (a stale ``*.tmp`` is ignored and
removed on resume).  Resuming skips the cases present in the parts.  An archive of another spec
(another sha256), or with an unreadable file, is refused with the file named, and nothing in it
is overwritten.
"""

from __future__ import annotations

import errno
import os
import platform
import shutil
import socket
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from insar_metrology.campaign.spec import METRICS, CampaignSpec, identity_digest, schema_changes, spec_from_identity
from insar_metrology.core.configtools import ConfigError, dump_yaml, load_yaml_mapping

__all__ = ['FORMAT', 'CASES', 'SERIES', 'versions', 'atomic_write', 'write_new', 'rows_table', 'write_part',
           'read_cases', 'done_indices', 'open_archive', 'add_hosts', 'load_archive_spec', 'write_series',
           'read_series']

FORMAT = 1
CASES = 'cases.parquet'
SERIES = 'series'
_DEPS = ('numpy', 'scipy', 'PyYAML', 'dask', 'distributed', 'pyarrow')


def versions() -> dict[str, str]:
    """The versions of Python, the package and its dependencies (``'absent'`` if not installed)."""
    out = {'python': platform.python_version(), 'platform': platform.platform()}
    for name in ('insar_metrology',) + _DEPS:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = 'absent'
    return out


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Any) -> None:
    """
    ``write(tmp_path)``, fsync, rename over ``path``, fsync its directory.  If any step raises,
    the temporary file is removed (and ``path`` is untouched) before the error propagates.
    """
    tmp = path.with_name(path.name + '.tmp')
    try:
        write(tmp)
        with open(tmp, 'rb+') as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(path.parent)


def _remove(path: Path) -> None:
    """Remove a temporary file or directory of ours, if it is there (errors ignored)."""
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
    except OSError:
        pass


def write_new(path: Path, write: Any, directory: bool = False) -> Path:
    """
    Create ``path``, which must not exist, whole or not at all: ``write(tmp)`` fills a temporary
    file (``directory``: a temporary directory) beside it, which is then linked (renamed) to
    ``path``.  An existing ``path`` is never replaced; on any error the temporary is removed.

    :raises FileExistsError: ``path`` exists (or appeared meanwhile).
    :raises OSError: the parent is missing or unwritable, or the write failed.
    """
    path = Path(path)
    if os.path.lexists(path):
        raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(path))
    parent = path.parent
    if directory:
        tmp = Path(tempfile.mkdtemp(prefix=f'.{path.name}.', suffix='.tmp', dir=parent))
    else:
        fd, name = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=parent)
        os.close(fd)
        tmp = Path(name)
    try:
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, (0o777 if directory else 0o666) & ~mask)  # (mkstemp/mkdtemp: owner only)
        write(tmp)
        if directory:
            for f in tmp.iterdir():
                if f.is_file():
                    with open(f, 'rb+') as fh:
                        os.fsync(fh.fileno())
            _fsync_dir(tmp)
            if os.path.lexists(path):                           # rename(2) would replace an empty directory
                raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(path))
            os.rename(tmp, path)
        else:
            with open(tmp, 'rb+') as fh:
                os.fsync(fh.fileno())
            os.link(tmp, path)                                  # fails if path exists: never replaces it
            tmp.unlink()
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(parent)
    return path


def rows_table(cs: CampaignSpec, rows: Iterable[dict], host: str) -> pa.Table:
    """The rows of finished cases as an Arrow table (schema of the module docstring)."""
    rows = sorted(rows, key=lambda r: r['index'])
    cols: dict[str, Any] = {
        'index': pa.array([r['index'] for r in rows], pa.int64()),
        'seed': pa.array([r['seed'] for r in rows], pa.int64()),
        'status': pa.array([r['status'] for r in rows], pa.string()),
        'reason': pa.array([r['reason'] for r in rows], pa.string()),
        'wall_s': pa.array([r['wall_s'] for r in rows], pa.float64()),
        'host': pa.array([r.get('host', host) for r in rows], pa.string()),
    }
    for d in cs.dispersions:
        cols[f'param.{d.key}'] = pa.array([r['params'][d.key] for r in rows], pa.float64())
    for k in METRICS:
        cols[f'metric.{k}'] = pa.array([r['metrics'][k] for r in rows], pa.float64())
    return pa.table(cols)


def write_part(out: Path, table: pa.Table) -> Path:
    """Write one finished chunk as ``cases.parquet/part-<first index>.parquet`` (atomically)."""
    first = int(table.column('index')[0].as_py())
    path = Path(out) / CASES / f'part-{first:09d}.parquet'
    if path.exists():
        raise ConfigError(f'{path}: already exists (cases {first}.. were archived twice)')
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))
    return path


def _parts(out: Path) -> list[Path]:
    return sorted((Path(out) / CASES).glob('part-*.parquet'))


def read_cases(out: str | Path) -> pa.Table:
    """Every archived case, one table sorted by index.  :raises ConfigError: an unreadable part (named)."""
    tables = []
    for p in _parts(Path(out)):
        try:
            tables.append(pq.read_table(p))
        except (pa.ArrowException, OSError) as err:
            raise ConfigError(f'{p}: unreadable archive part ({err}); nothing was changed') from None
    if not tables:
        return pa.table({'index': pa.array([], pa.int64())})
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowInvalid as err:
        raise ConfigError(f'{Path(out) / CASES}: parts of different schemas ({err})') from None
    return table.sort_by('index')


def done_indices(out: str | Path) -> set[int]:
    """The indices of the archived cases (ok and failed)."""
    return set(read_cases(out).column('index').to_pylist())


def _meta_path(out: Path) -> Path:
    return Path(out) / 'campaign.yaml'


def _read_meta(out: Path) -> dict:
    path = _meta_path(out)
    meta = load_yaml_mapping(path)
    if meta.get('format') != FORMAT or 'spec_sha256' not in meta or 'spec' not in meta:
        raise ConfigError(f'{path}: not a campaign archive of format {FORMAT} '
                          '(expected format, spec_sha256, spec)')
    return meta


def load_archive_spec(out: str | Path) -> tuple[CampaignSpec, dict]:
    """
    The spec an archive was run with, rebuilt from ``campaign.yaml`` (its sha256 checked against
    the stored text), and the metadata; ``meta['schema_changes']`` lists the scenario keys this
    version of the package has added (``+key``, at their defaults) or dropped (``-key``) since.
    """
    path = _meta_path(Path(out))
    meta = _read_meta(Path(out))
    if identity_digest(meta['spec']) != meta['spec_sha256']:
        raise ConfigError(f'{path}: spec_sha256: {meta["spec_sha256"]} does not match its spec '
                          f'({identity_digest(meta["spec"])}): the file was edited')
    cs = spec_from_identity(meta['spec'], str(path))
    meta['schema_changes'] = schema_changes(meta['spec'], cs.identity())
    return cs, meta


def open_archive(out: str | Path, cs: CampaignSpec) -> set[int]:
    """
    Create the archive for ``cs`` or reopen it to resume: the indices already done.

    :raises ConfigError: ``DIR`` holds something else, another spec, or an unreadable part.
    """
    out = Path(out)
    meta_path = _meta_path(out)
    if meta_path.exists():
        meta = _read_meta(out)
        if meta['spec_sha256'] != cs.digest():
            changes = schema_changes(meta['spec'], cs.identity())
            if changes and spec_from_identity(meta['spec'], str(meta_path)).digest() == cs.digest():
                raise ConfigError(f'{meta_path}: spec: written by a version of the package with another '
                                  f'scenario schema ({", ".join(changes)}); resuming would mix two '
                                  'versions: nothing was changed (use the version in versions, or another --out)')
            raise ConfigError(f'{meta_path}: spec_sha256: the archive holds another campaign '
                              f'({meta["spec_sha256"][:12]}...) than {cs.source} ({cs.digest()[:12]}...); '
                              'nothing was changed (use another --out)')
        done = done_indices(out)
        for where in (out, out / CASES, out / SERIES):         # a killed write's temporaries (atomic_write)
            for stale in where.glob('*.tmp'):
                if stale.is_file() and not stale.is_symlink():
                    stale.unlink()
        return done
    if os.path.lexists(out) and not out.is_dir():
        raise ConfigError(f'{out}: not a directory (an archive is a directory); nothing was changed')
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f'{out}: not empty and not a campaign archive (no campaign.yaml); nothing was changed')
    try:
        (out / CASES).mkdir(parents=True, exist_ok=True)
        (out / SERIES).mkdir(exist_ok=True)
    except OSError as err:
        raise ConfigError(f'{out}: cannot create the archive directory ({err.strerror})') from None
    meta = {'format': FORMAT, 'name': cs.config.name, 'spec_file': cs.source, 'spec_sha256': cs.digest(),
            'versions': versions(), 'hosts': [], 'spec': cs.identity()}
    atomic_write(meta_path, lambda tmp: tmp.write_text(dump_yaml(meta), encoding='utf-8'))
    return set()


def add_hosts(out: str | Path, hosts: Iterable[str]) -> None:
    """Add ``hosts`` to ``campaign.yaml``'s host list (atomic rewrite; the spec is untouched)."""
    out = Path(out)
    meta = _read_meta(out)
    meta['hosts'] = sorted(set(meta.get('hosts') or []) | set(hosts) | {socket.gethostname()})
    text = dump_yaml(meta)
    atomic_write(_meta_path(out), lambda tmp: tmp.write_text(text, encoding='utf-8'))


def write_series(out: str | Path, index: int, series: dict) -> Path:
    """Write a retained case's time series as ``series/case-<index>.parquet`` (atomically)."""
    path = Path(out) / SERIES / f'case-{int(index):09d}.parquet'
    table = pa.table({k: pa.array(v) for k, v in series.items()})
    atomic_write(path, lambda tmp: pq.write_table(table, tmp))
    return path


def read_series(out: str | Path, index: int) -> pa.Table:
    """A retained case's time series.  :raises ConfigError: not retained or unreadable (named)."""
    path = Path(out) / SERIES / f'case-{int(index):09d}.parquet'
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as err:
        raise ConfigError(f'{path}: no readable time series of case {index} ({err})') from None

