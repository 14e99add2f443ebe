"""
``bag salvage`` never loses the record of what a bag held, and ``bag verify`` checks metadata.yaml
against the segments (real bags of the project's writer, seeded damage):

- a segment listed in metadata.yaml but missing: salvage refuses in one line and changes nothing,
  and verify still reports it (it used to rebuild the metadata as an empty bag and exit 0);
- segments of which nothing is readable: salvage refuses to rewrite the metadata to an empty bag;
- every rewrite keeps the old metadata.yaml in ``_damaged/``, and a second salvage never
  overwrites a file an earlier one kept there (numbered names, reported);
- verify reports a metadata.yaml that is inconsistent with the segments (no ``files``, a topic not
  listed, per-topic or total counts that differ, an unlisted segment file), one line each, exit 1,
  changing nothing.
"""

from __future__ import annotations

import json
import hashlib
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from insar_metrology.bag import read_messages, salvage, verify_bag
from insar_metrology.bag.layout import read_metadata
from insar_metrology.bag.verify import verify_mcap_file
from insar_metrology.cli import main
from test_bag_corruption import make_bag

SEED = 20261217


@pytest.fixture(scope='module')
def made(tmp_path_factory):
    """One MCAP and one sqlite3 bag of 300 messages in 3 segments (the corruption tests' bag)."""
    root = tmp_path_factory.mktemp('meta')
    out = {}
    for storage in ('mcap', 'sqlite3'):
        make_bag(root / f'rec_{storage}', storage)
        out[storage] = root / f'rec_{storage}'
    return out


def copy(made: dict, storage: str, tmp_path: Path, name: str = 'rec') -> Path:
    bag = tmp_path / name
    shutil.copytree(made[storage], bag)
    return bag


def tree(bag: Path) -> dict[str, str]:
    """sha256 of every file under ``bag`` (relative path -> digest)."""
    return {str(p.relative_to(bag)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(bag.rglob('*')) if p.is_file()}


def cli(argv: list[str], capsys) -> tuple[int, str, str]:
    rc = main(argv)
    out, err = capsys.readouterr()
    assert 'Traceback' not in err
    return rc, out, err


def flip_in_a_chunk(fpath: Path, rng: np.random.Generator) -> bytes:
    """Flip one bit inside the records of a chunk drawn from ``rng`` (a real, detected damage)."""
    chunks = verify_mcap_file(fpath).chunks
    chunk = chunks[int(rng.integers(len(chunks)))]
    data = bytearray(fpath.read_bytes())
    at = chunk.offset + 60 + int(rng.integers(chunk.length - 60))
    data[at] ^= 1 << int(rng.integers(8))
    fpath.write_bytes(bytes(data))
    return bytes(data)


# -- B3: a missing segment ---------------------------------------------------------------------
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_salvage_refuses_a_missing_segment_and_verify_still_reports_it(made, tmp_path, capsys, storage):
    bag = copy(made, storage, tmp_path)
    ext = '.mcap' if storage == 'mcap' else '.db3'
    listed = read_metadata(bag)['files']
    k = int(np.random.default_rng([SEED, 1]).integers(len(listed)))
    name = Path(listed[k]['path']).name
    held = listed[k]['message_count']
    (bag / name).unlink()
    before = tree(bag)
    rc, out, err = cli(['bag', 'salvage', str(bag)], capsys)
    assert rc == 1 and out == ''
    assert err == (f'insar-metrology bag salvage: error: {bag}: segment {name} listed in metadata.yaml '
                   f'is missing (it held {held} of the 300 messages listed); refusing to rewrite '
                   'metadata.yaml to list fewer messages (nothing changed; restore the file, or move '
                   'metadata.yaml away to rebuild it from the segments that are left)\n')
    assert tree(bag) == before and not (bag / '_damaged').exists()     # nothing changed
    rc, out, err = cli(['bag', 'verify', str(bag)], capsys)
    assert rc == 1 and err == (f'insar-metrology bag verify: error: {bag / name}: listed in '
                               'metadata.yaml but missing\n')
    assert tree(bag) == before
    # every segment gone: the same refusal (it used to write a metadata of 0 segments, exit 0)
    for f in bag.glob(f'*{ext}'):
        f.unlink()
    before = tree(bag)
    rc, _, err = cli(['bag', 'salvage', str(bag)], capsys)
    assert rc == 1 and 'segment(s) listed in metadata.yaml are missing' in err
    assert tree(bag) == before and read_metadata(bag)['message_count'] == 300
    assert cli(['bag', 'verify', str(bag)], capsys)[0] == 1


def test_a_damaged_file_name_in_the_metadata_is_rebuilt_and_the_old_one_kept(made, tmp_path, capsys):
    """A listed name that is not in the directory while the segments hold every listed message."""
    bag = copy(made, 'mcap', tmp_path)
    meta = bag / 'metadata.yaml'
    text = meta.read_text(encoding='utf-8').replace('rec_mcap_1.mcap', 'rec_mcap_1.mcaq')
    meta.write_text(text, encoding='utf-8')
    rc, out, err = cli(['bag', 'salvage', str(bag)], capsys)
    assert rc == 0 and err == ''
    assert (bag / '_damaged' / 'metadata.yaml').read_text(encoding='utf-8') == text
    assert 'kept: metadata.yaml -> _damaged/metadata.yaml' in out
    assert len(list(read_messages(bag))) == 300 and verify_bag(bag).ok


# -- B3: nothing readable ------------------------------------------------------------------------
def test_salvage_refuses_to_rewrite_a_bag_of_which_nothing_is_readable(made, tmp_path, capsys):
    bag = copy(made, 'mcap', tmp_path)
    for f in sorted(bag.glob('*.mcap')):
        f.write_bytes(b'')                           # three zero-length segments
    before = tree(bag)
    rc, out, err = cli(['bag', 'salvage', str(bag)], capsys)
    assert rc == 1 and out == ''
    assert err == (f'insar-metrology bag salvage: error: {bag}: no readable message in its 3 segment '
                   f'file(s) ({bag}/rec_mcap_0.mcap: not an MCAP file (no MCAP magic at offset 0)), and '
                   'metadata.yaml lists 300; refusing to rewrite it to an empty bag (nothing changed; '
                   f'`insar-metrology bag verify {bag}` names the damage)\n')
    assert tree(bag) == before
    assert cli(['bag', 'verify', str(bag)], capsys)[0] == 1


# -- B2: a second salvage keeps every earlier copy ---------------------------------------------------
def test_a_second_salvage_keeps_every_copy_the_first_kept(made, tmp_path, capsys):
    bag = copy(made, 'mcap', tmp_path)
    rng = np.random.default_rng([SEED, 2])
    assert salvage(bag).kept == [] and not (bag / '_damaged').exists()    # intact: nothing kept
    seg = bag / 'rec_mcap_0.mcap'
    meta0 = (bag / 'metadata.yaml').read_bytes()
    first = flip_in_a_chunk(seg, rng)
    rc, out, _ = cli(['bag', 'salvage', str(bag)], capsys)
    assert rc == 0
    assert '  kept: rec_mcap_0.mcap -> _damaged/rec_mcap_0.mcap\n' in out
    assert (bag / '_damaged' / 'rec_mcap_0.mcap').read_bytes() == first
    assert (bag / '_damaged' / 'metadata.yaml').read_bytes() == meta0
    meta1 = (bag / 'metadata.yaml').read_bytes()
    n1 = verify_bag(bag).messages
    second = flip_in_a_chunk(seg, rng)               # the salvaged segment is damaged again
    rc, out, _ = cli(['bag', 'salvage', str(bag)], capsys)
    assert rc == 0
    assert ('  kept: rec_mcap_0.mcap -> _damaged/rec_mcap_0.1.mcap (earlier copies kept: '
            '_damaged/rec_mcap_0.mcap)\n') in out
    assert ('  kept: metadata.yaml -> _damaged/metadata.1.yaml (earlier copies kept: '
            '_damaged/metadata.yaml)\n') in out
    damaged = bag / '_damaged'
    assert (damaged / 'rec_mcap_0.mcap').read_bytes() == first            # the first original, kept
    assert (damaged / 'rec_mcap_0.1.mcap').read_bytes() == second
    assert (damaged / 'metadata.yaml').read_bytes() == meta0
    assert (damaged / 'metadata.1.yaml').read_bytes() == meta1
    report = verify_bag(bag)
    assert report.ok and 0 < report.messages < n1
    assert report.notes == ['_damaged/ holds 4 file(s) an earlier salvage kept (the originals of what '
                            'it rewrote): metadata.1.yaml, metadata.yaml, rec_mcap_0.1.mcap, '
                            'rec_mcap_0.mcap']


def test_salvage_json_lists_what_it_kept(made, tmp_path, capsys):
    """``bag salvage --json``: what it kept in _damaged/ and whether it rewrote metadata.yaml."""
    bag = copy(made, 'mcap', tmp_path)
    rc, out, _ = cli(['bag', 'salvage', str(bag), '--json'], capsys)
    got = json.loads(out)
    assert rc == 0 and got['kept'] == [] and got['metadata_rewritten'] is False     # intact: nothing
    first = flip_in_a_chunk(bag / 'rec_mcap_0.mcap', np.random.default_rng([SEED, 3]))
    rc, out, _ = cli(['bag', 'salvage', str(bag), '--json'], capsys)
    got = json.loads(out)
    assert rc == 0 and got['metadata_rewritten'] is True
    assert got['kept'] == ['rec_mcap_0.mcap -> _damaged/rec_mcap_0.mcap', 'metadata.yaml -> _damaged/metadata.yaml']
    assert (bag / '_damaged' / 'rec_mcap_0.mcap').read_bytes() == first


# -- B4: metadata.yaml against the segments ---------------------------------------------------------
def edit_metadata(bag: Path, change) -> None:
    meta = bag / 'metadata.yaml'
    data = yaml.safe_load(meta.read_text(encoding='utf-8'))
    change(data['rosbag2_bagfile_information'])
    meta.write_text(yaml.safe_dump(data, sort_keys=False), encoding='utf-8')


def _drop_topic(info):
    info['topics_with_message_count'] = [e for e in info['topics_with_message_count']
                                         if e['topic_metadata']['name'] != '/edm/point']


def _recount_topic(info):
    for e in info['topics_with_message_count']:
        if e['topic_metadata']['name'] == '/mast/pose':
            e['message_count'] += 7


def _recount_total(info):
    info['message_count'] = 299


def _unlist_segment(info):
    last = info['relative_file_paths'].pop()
    info['files'] = [f for f in info['files'] if f['path'] != last]


METADATA_CASES = {
    'no files': (lambda info: info.pop('files'),
                 ["{meta}: no 'files' (truncated or incomplete metadata; `insar-metrology bag salvage "
                  "{bag}` rebuilds it)"]),
    'topic not listed': (_drop_topic,
                         ['{meta}: topic /edm/point (150 messages in the segments) is not listed']),
    'topic count': (_recount_topic,
                    ['{meta}: topic /mast/pose: lists 157 messages, the segments hold 150']),
    'total count': (_recount_total,
                    ['{meta}: message_count 299 is not the 300 messages of its files']),
}


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
@pytest.mark.parametrize('case', sorted(METADATA_CASES))
def test_verify_reports_metadata_that_disagrees_with_the_segments(made, tmp_path, capsys, storage, case):
    bag = copy(made, storage, tmp_path)
    change, expected = METADATA_CASES[case]
    edit_metadata(bag, change)
    before = tree(bag)
    expected = [e.format(meta=bag / 'metadata.yaml', bag=bag) for e in expected]
    report = verify_bag(bag)
    assert not report.ok and report.all_problems() == expected
    rc, out, err = cli(['bag', 'verify', str(bag)], capsys)
    assert rc == 1 and err == f'insar-metrology bag verify: error: {expected[0]}\n'
    assert [ln for ln in out.splitlines() if ln.startswith('  problem: ')] == \
        [f'  problem: {e}' for e in expected]
    assert tree(bag) == before                       # verify changed nothing
    assert cli(['bag', 'salvage', str(bag)], capsys)[0] == 0      # salvage rebuilds it
    assert verify_bag(bag).ok and len(list(read_messages(bag))) == 300


def test_verify_reports_an_unlisted_segment_and_a_truncated_metadata(made, tmp_path, capsys):
    bag = copy(made, 'mcap', tmp_path)
    edit_metadata(bag, _unlist_segment)
    report = verify_bag(bag)
    assert f'{bag}/rec_mcap_2.mcap: a segment file that metadata.yaml does not list' in report.all_problems()
    # metadata.yaml cut where a crash (or a full disk) leaves it: still YAML, topics and files gone
    bag = copy(made, 'mcap', tmp_path, 'cut')
    meta = bag / 'metadata.yaml'
    text = meta.read_text(encoding='utf-8')
    cut = text[:text.index('/edm/point')]
    cut = cut[:cut.rindex('\n  - topic_metadata:')] + '\n'
    meta.write_text(cut, encoding='utf-8')
    before = tree(bag)
    rc, out, err = cli(['bag', 'verify', str(bag)], capsys)
    assert rc == 1 and tree(bag) == before
    problems = [ln[len('  problem: '):] for ln in out.splitlines() if ln.startswith('  problem: ')]
    assert f"{meta}: no 'files' (truncated or incomplete metadata; `insar-metrology bag salvage {bag}` " \
        'rebuilds it)' in problems
    assert any(p.startswith(f'{meta}: topic /edm/point (') and p.endswith('is not listed') for p in problems)
    assert cli(['bag', 'salvage', str(bag)], capsys)[0] == 0
    assert (bag / '_damaged' / 'metadata.yaml').read_text(encoding='utf-8') == cut
    assert verify_bag(bag).ok
