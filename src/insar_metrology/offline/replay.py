"""
``insar-metrology replay BAG [--config FILE] [--set KEY=VALUE] [--now stamp|receive] [--json]``:
re-run the estimator core offline on the sensor topics of a recording.

A recording of ``insar-metrology run --bag DIR`` holds the sensor topics (``camera/led1..3``,
``laser/reflector``), the truth (``truth/outboard_pose``), the live estimates (``baseline``), the
diagnostics, and in its ``custom_data`` the estimator's scenario (``insar_metrology.config``,
YAML), seed and name.

Replay feeds the sensor messages in bag order (the recorder's receive order) through the same
:class:`~insar_metrology.core.assembler.MeasurementAssembler` and
:class:`~insar_metrology.core.estimator.BaselineEstimator` as the live ``estimator`` node, with
``now_ns`` = the message's own stamp (``--now stamp``, default: the acquisition time, the sim
time the live estimator's clock follows on the accelerated clock; independent of how fast the
recording ran) or its receive time (``--now receive``: the recorder's clock, wall time unless the
recorder ran on sim time), and ``release(flush=True)`` at the end.  The assembler releases a stamp once
every sensor has delivered, so the order of arrival within a stamp does not matter.  It mirrors
the node's fusion rules: filter time ``t = (stamp_ns - origin_ns) * 1e-9`` with
``origin_ns`` = first fused stamp - dt; camera first, then laser; nothing published until the
first accepted update; a non-finite estimate or a covariance that is not positive definite
re-initialises the filter.  Everything is deterministic (no clock, no randomness).

A dual-side recording (issue #16) without ``--namespace``: both sides' estimators and the combiner
(:func:`insar_metrology.offline.dual.replay_dual`), compared with the recorded ``<side>/baseline``
and ``dual/baseline``.

With the recording's own config it reproduces the live ``baseline`` (position, orientation and
published covariance) to round-off; with ``--config`` / ``--set`` it re-runs other filter settings
on the same data and prints the metrics against the recorded truth.  What the replay cannot see:
run-time parameter changes made during the recording (they are not in the bag).

Frames and units follow :mod:`insar_metrology.core.messages`: ``m`` [m] in ICS, ``M`` =
dcm_ocs_from_ics, covariance 6 x 6 (x, y, z, rot x, rot y, rot z) in ICS axes [m^2, m rad, rad^2].

Without ROS.  The messages are decoded by rosbags' type store (:mod:`insar_metrology.bag.decode`)
and checked and converted by :mod:`insar_metrology.core.messages`, the functions the nodes use
through ``nodes.convert``; neither this module nor ``analyze`` imports rclpy or a ROS message
package, so both run where ROS is not installed (``tests/offline/test_no_ros.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from insar_metrology.bag.layout import CONFIG_KEY, SCENARIO_KEY, SEED_KEY
from insar_metrology.core.configtools import ConfigError, SubParsers
from insar_metrology.view.config import ViewConfig, add_view_arguments, view_config
from insar_metrology.nodes.topics import body_topic_names, dual_side_topic_names, load_contract, topic_names

if TYPE_CHECKING:
    from insar_metrology.core.config import ScenarioConfig

__all__ = ['RecordingError', 'Recording', 'ReplayResult', 'OfflineEstimator', 'load_recording',
           'recorded_config', 'replay', 'compare_estimates', 'replay_config', 'CONFIG_KEY',
           'SEED_KEY', 'SCENARIO_KEY']


# contract topics, relative to the mast's namespace (msgs_spec/topics.yaml)
_TOPICS = topic_names()
TRUTH, BASELINE, DIAGNOSTICS = _TOPICS['truth_pose'], _TOPICS['baseline'], _TOPICS['diagnostics']
LEDS = tuple(_TOPICS[f'led{j}'] for j in (1, 2, 3))
LASER = _TOPICS['laser']
# the dual-side combiner's output (issue #16): a baseline of the two masts, not a mast's own
_DUAL_BASELINE = '/' + {**dual_side_topic_names(), **body_topic_names()}.get('dual_baseline', 'dual/baseline')


class RecordingError(ValueError):
    """A bag cannot be analysed or replayed; the message names the path or the topic."""


@dataclass
class Recording:
    """
    What a recording holds, decoded (see :func:`load_recording`).

    :ivar path: the bag directory.
    :ivar namespace: the mast's namespace (``''`` for the root).
    :ivar custom_data: the bag's ``custom_data`` (str -> str).
    :ivar counts: messages per (absolute) topic.
    :ivar sensors: sensor messages in bag order: ``(kind, j, receive_ns, msg)`` with kind
        ``'led'`` (j = marker 0..2) or ``'laser'`` (j = 0); ``msg`` a ``PointStamped`` as rosbags
        decodes it (:func:`insar_metrology.bag.decode.decode_message`).
    :ivar truth: stamp [ns] -> ``(m, M)``.
    :ivar estimates: stamp [ns] -> ``(m, M, cov6)``, the live ``baseline``.
    :ivar diagnostics: ``(receive_ns, {key: value})`` of every ``DiagnosticStatus``, in order.
    :ivar rejected: messages that failed the conversion checks: topic -> count.
    """

    path: Path
    namespace: str
    custom_data: dict
    counts: dict
    sensors: list = field(default_factory=list)
    truth: dict = field(default_factory=dict)
    estimates: dict = field(default_factory=dict)
    diagnostics: list = field(default_factory=list)
    rejected: dict = field(default_factory=dict)

    def topic(self, relative: str) -> str:
        """Absolute name of a contract topic under the recording's namespace."""
        return f'{self.namespace}/{relative}'

    @property
    def seed(self) -> int | None:
        text = self.custom_data.get(SEED_KEY)
        return int(text) if text not in (None, '') else None


@dataclass
class ReplayResult:
    """
    :ivar cfg: the scenario the replay ran.
    :ivar estimates: stamp [ns] -> ``(m, M, cov6)`` as the node would have published them.
    :ivar nis: stamp [ns] -> ``(NIS camera + laser, their dof)``, every fused stamp.
    :ivar fused: stamps fused; ``rejected``: sensor -> messages refused (checks, assembler).
    """

    cfg: object
    estimates: dict = field(default_factory=dict)
    nis: dict = field(default_factory=dict)
    fused: int = 0
    rejected: dict = field(default_factory=lambda: {'camera': 0, 'laser': 0})
    safe_entries: int = 0
    now: str = 'stamp'


# ---------------------------------------------------------------------------- reading
def _check_types(path: Path, topics: dict, ns: str) -> None:
    """The recorded type of every contract topic of the mast is the contract's (``msgs_spec/topics.yaml``)."""
    for t in load_contract():
        name = t['name'] if t['name'].startswith('/') else f'{ns}/{t["name"]}'
        if name in topics and topics[name] != t['type']:
            raise RecordingError(f'{path}: {name} was recorded as {topics[name]}, the contract '
                                 f'(msgs_spec/topics.yaml) says {t["type"]}')


def _find_namespace(path: Path, topics: dict, namespace: str | None) -> str:
    if namespace is not None:
        ns = '/' + namespace.strip('/') if namespace.strip('/') else ''
        if f'{ns}/{BASELINE}' not in topics:
            raise RecordingError(f'{path}: no {ns}/{BASELINE} topic in the bag (topics: '
                                 f'{", ".join(sorted(topics)) or "none"})')
        return ns
    found = sorted(t[:-len(BASELINE) - 1] for t in topics
                   if (t == f'/{BASELINE}' or t.endswith(f'/{BASELINE}')) and t != _DUAL_BASELINE)
    if not found:
        raise RecordingError(f'{path}: no /{BASELINE} topic in the bag (the estimates; topics: '
                             f'{", ".join(sorted(topics)) or "none"})')
    if len(found) > 1:
        raise RecordingError(f'{path}: several masts recorded ({", ".join(f"{n}/{BASELINE}" for n in found)}); '
                             'choose one with --namespace')
    return found[0]


def load_recording(path: str | Path, namespace: str | None = None) -> Recording:
    """
    Read and decode a recording, with rosbags (no ROS needed).

    :param namespace: the mast's namespace; by default the one of the only ``.../baseline`` topic.
    :raises RecordingError: not a bag, unreadable, damaged (a chunk CRC, the framing, sqlite3
        integrity: checked before reading), no ``baseline`` topic, a contract topic of another
        type, or a message that does not decode (naming the path and the topic).
    """
    from insar_metrology.bag import BagError
    from insar_metrology.bag.layout import read_metadata

    path = Path(path)
    if not path.is_dir():
        raise RecordingError(f'{path}: not a directory (expected a rosbag2 bag directory)')
    try:
        info = read_metadata(path)
    except BagError as err:
        raise RecordingError(str(err)) from None
    if info is None:
        raise RecordingError(f'{path}: not a rosbag2 bag (no metadata.yaml; an unclosed recording '
                             f'can be recovered with `insar-metrology bag salvage {path}`)')
    _verify(path)
    topics = {e['topic_metadata']['name']: e['topic_metadata']['type']
              for e in info.get('topics_with_message_count') or []}
    ns = _find_namespace(path, topics, namespace)
    _check_types(path, topics, ns)
    rec = Recording(path=path, namespace=ns, custom_data=dict(info.get('custom_data') or {}),
                    counts={})
    _read_into(rec)
    if not rec.estimates:
        raise RecordingError(f'{path}: no {rec.topic(BASELINE)} messages (the estimates) in the bag')
    return rec


def _verify(path: Path) -> None:
    """Refuse a damaged bag (:func:`insar_metrology.bag.verify.verify_bag`)."""
    from insar_metrology.bag import BagError
    from insar_metrology.bag.verify import verify_bag

    try:
        report = verify_bag(path)
    except BagError as err:
        raise RecordingError(str(err)) from None
    if not report.ok:
        more = len(report.all_problems()) - 1
        also = f' (and {more} more problem(s))' if more else ''
        raise RecordingError(f'{report.first_problem()}{also}; `insar-metrology bag salvage '
                             f'{path}` recovers the good chunks')


def _read_into(rec: Recording) -> None:
    """Decode the bag's messages of the mast's topics into ``rec`` (see :class:`Recording`)."""
    from insar_metrology.bag import BagError, read_messages
    from insar_metrology.bag.decode import decode_message

    kinds = {rec.topic(t): ('led', j) for j, t in enumerate(LEDS)}
    kinds[rec.topic(LASER)] = ('laser', 0)
    wanted = set(kinds) | {rec.topic(TRUTH), rec.topic(BASELINE), rec.topic(DIAGNOSTICS)}
    try:
        for bm in read_messages(rec.path):
            rec.counts[bm.topic] = rec.counts.get(bm.topic, 0) + 1
            if bm.topic not in wanted:
                continue
            try:
                msg = decode_message(bm)
            except BagError as err:
                raise RecordingError(f'{rec.path}: {err}') from None
            _file_message(rec, kinds, bm.topic, bm.stamp_ns, msg)
    except RecordingError:
        raise
    except BagError as err:
        raise RecordingError(str(err)) from None
    except Exception as err:  # noqa: BLE001  (rosbags reader errors: say which bag)
        raise RecordingError(f'{rec.path}: cannot read the bag: {type(err).__name__}: {err}') from None


def _file_message(rec: Recording, kinds: dict, topic: str, receive_ns: int, msg: object) -> None:
    """One decoded message into ``rec``; one that fails the conversion checks is counted."""
    from insar_metrology.core.messages import MeasurementError, msg_to_baseline, msg_to_pose

    try:
        if topic in kinds:
            rec.sensors.append((*kinds[topic], receive_ns, msg))
        elif topic == rec.topic(TRUTH):
            t, m, M = msg_to_pose(msg, topic)
            rec.truth[t] = (m, M)
        elif topic == rec.topic(BASELINE):
            t, m, M, C = msg_to_baseline(msg)
            rec.estimates[t] = (m, M, C)
        else:
            for st in msg.status:
                rec.diagnostics.append((receive_ns, {kv.key: kv.value for kv in st.values}))
    except MeasurementError:
        rec.rejected[topic] = rec.rejected.get(topic, 0) + 1


def recorded_config(rec: Recording, fallback: str | Path | None = None) -> ScenarioConfig:
    """
    The scenario stored in the bag (``custom_data['insar_metrology.config']``; in a dual-side
    recording the side's own, ``insar_metrology.config.<namespace>``), validated; or, if the bag
    has none, the one of ``fallback`` (a config file).

    :raises RecordingError: neither is available; ConfigError: the stored config is invalid.
    """
    import yaml

    from insar_metrology.core.config import ScenarioConfig, load_scenario
    from insar_metrology.core.configtools import from_mapping, parse_yaml

    key = f'{CONFIG_KEY}.{rec.namespace.strip("/")}'
    key = key if rec.namespace.strip('/') and rec.custom_data.get(key) else CONFIG_KEY
    text = rec.custom_data.get(key)
    if text:
        source = f'{rec.path}/metadata.yaml custom_data {key}'
        try:
            data = parse_yaml(text)
        except yaml.YAMLError as err:
            raise ConfigError(f'{source}: malformed YAML: {err}') from None
        return from_mapping(ScenarioConfig, data, source=source)
    if fallback is not None:
        return load_scenario(fallback)
    raise RecordingError(f'{rec.path}: the bag has no {CONFIG_KEY} in its custom_data (recorded by '
                         'an older version?); pass the scenario with --config FILE')


def replay_config(rec: Recording, config: str | Path | None = None, overrides: Sequence[str] = (),
                  base: ScenarioConfig | None = None) -> ScenarioConfig:
    """
    The scenario of a replay: the recorded one, or ``config`` (a file) with the recording's
    ``simulation`` section (dt, seed, settle time describe the recorded data, not the filter),
    then ``overrides`` (``'filter.process_noise_scale=4'``, validated like a file).
    """
    from insar_metrology.core.config import load_scenario
    from insar_metrology.core.configtools import apply_overrides

    recorded = base if base is not None else recorded_config(rec, fallback=config)
    cfg = recorded
    if config is not None:
        cfg = dataclasses.replace(load_scenario(config), simulation=recorded.simulation)
    return apply_overrides(cfg, overrides)


# ---------------------------------------------------------------------------- the filter
class OfflineEstimator:
    """
    The ``estimator`` node's fusion without ROS: the same
    :class:`~insar_metrology.core.fusion.FusionEngine`, fed from recorded messages through the
    node's own conversions and checks.  Feed parts with :meth:`add_marker` / :meth:`add_laser`,
    then :meth:`release`.

    :param cfg: the scenario (:class:`~insar_metrology.core.config.ScenarioConfig`).
    """

    def __init__(self, cfg: ScenarioConfig) -> None:
        from insar_metrology.core.fusion import FusionEngine

        self.cfg = cfg
        self.engine = FusionEngine(cfg, part_names=LEDS + (LASER,))
        self.f = cfg.camera.focal_length_m
        self.result = ReplayResult(cfg=cfg)

    def add_marker(self, j: int, msg: Any, now_ns: int) -> None:
        """Marker ``j`` (0..2) of a ``PointStamped`` in frame ``att``; bad input is counted."""
        from insar_metrology.core.assembler import PartRejected
        from insar_metrology.core.messages import FRAME_ATT, MeasurementError, image_point, point_to_array

        what = LEDS[j]
        try:
            t_ns, p = point_to_array(msg, FRAME_ATT, what)
            self.engine.add_marker(j, t_ns, image_point(p, self.f, what), now_ns)
        except (MeasurementError, PartRejected):
            self.result.rejected['camera'] += 1

    def add_laser(self, msg: Any, now_ns: int) -> None:
        """The laser vector of a ``PointStamped`` in frame ``edm``; bad input is counted."""
        from insar_metrology.core.assembler import PartRejected
        from insar_metrology.core.messages import FRAME_EDM, MeasurementError, point_to_array

        try:
            t_ns, v = point_to_array(msg, FRAME_EDM, LASER)
            self.engine.add_laser(t_ns, v, now_ns)
        except (MeasurementError, PartRejected):
            self.result.rejected['laser'] += 1

    def release(self, now_ns: int, flush: bool = False) -> None:
        from insar_metrology.core.messages import baseline_covariance, baseline_from_values, baseline_values

        for event in self.engine.release(now_ns, flush=flush):
            self.result.fused += 1
            self.result.nis[event.t_ns] = event.nis_total
            if event.output is not None:
                # the float64 the node publishes (nodes.convert.baseline_cdr packs these values),
                # read back as a subscriber does: the numbers a subscriber receives
                out = event.output
                _, m, M, C = baseline_from_values(event.t_ns, baseline_values(out, baseline_covariance(out)))
                self.result.estimates[event.t_ns] = (m, M, C)
        self.result.safe_entries = self.engine.safe_entries


def replay(rec: Recording, cfg: ScenarioConfig, now: str = 'stamp') -> ReplayResult:
    """
    Run :class:`OfflineEstimator` on the sensor messages of ``rec``, in bag order.

    :param now: the assembler's clock: ``'stamp'`` (the message's own stamp) or ``'receive'``
        (the recorder's receive time).
    :raises RecordingError: the bag has no sensor messages.
    """
    from insar_metrology.core.messages import stamp_ns

    if now not in ('receive', 'stamp'):
        raise ValueError(f"now must be 'receive' or 'stamp', got {now!r}")
    if not rec.sensors:
        raise RecordingError(f'{rec.path}: no sensor messages ({", ".join(rec.topic(t) for t in (*LEDS, LASER))}) '
                             'in the bag: nothing to replay')
    off = OfflineEstimator(cfg)
    off.result.now = now
    for kind, j, receive_ns, msg in rec.sensors:
        now_ns = receive_ns if now == 'receive' else stamp_ns(msg.header.stamp)
        if kind == 'led':
            off.add_marker(j, msg, now_ns)
        else:
            off.add_laser(msg, now_ns)
        off.release(now_ns)
    off.release(0, flush=True)
    return off.result


def compare_estimates(reference: dict, other: dict) -> dict:
    """
    Largest differences between two ``stamp -> (m, M, cov6)`` maps on their common stamps.

    :return: ``common``, ``only_reference``, ``only_other`` (stamp counts), ``max_position_m``,
        ``max_attitude_rad`` (angle of ``M_a M_b^T``), ``max_covariance`` (absolute, per entry)
        and ``max_covariance_rel`` (divided by the largest |entry| of the reference).
    """
    from insar_metrology.core.frames import rotvec_from_dcm

    common = sorted(set(reference) & set(other))
    dp = da = dc = dcr = 0.0
    for t in common:
        m1, M1, C1 = reference[t]
        m2, M2, C2 = other[t]
        dp = max(dp, float(np.abs(m1 - m2).max()))
        da = max(da, float(np.linalg.norm(rotvec_from_dcm(M1 @ M2.T))))
        d = float(np.abs(C1 - C2).max())
        dc = max(dc, d)
        dcr = max(dcr, d / float(np.abs(C1).max()))
    return {'common': len(common), 'only_reference': len(set(reference) - set(other)),
            'only_other': len(set(other) - set(reference)), 'max_position_m': dp,
            'max_attitude_rad': da, 'max_covariance': dc, 'max_covariance_rel': dcr}


def replay_metrics(rec: Recording, result: ReplayResult) -> dict:
    """``graph_metrics`` of the replayed estimates against the recorded truth."""
    from insar_metrology.metrics import GraphRun, graph_metrics

    return graph_metrics(GraphRun(cfg=result.cfg, truth=rec.truth, estimates=result.estimates,
                                  nis=result.nis))


# ---------------------------------------------------------------------------- command
REPRODUCE_TOL = 1e-9


def run_replay(bag: str | Path, config: str | Path | None = None, overrides: Sequence[str] = (),
               now: str = 'stamp', namespace: str | None = None, view: ViewConfig | None = None,
               view_speed: float = 1.0, view_wait_s: float = 30.0) -> dict:
    """
    Everything ``replay`` prints, as a dict (see :func:`add_replay_command`); with ``view``, the
    replay is also played to a Foxglove view (:func:`~insar_metrology.offline.replay_view.show_replay`).
    """
    rec = load_recording(bag, namespace)
    recorded = recorded_config(rec, fallback=config)
    cfg = replay_config(rec, config if rec.custom_data.get(CONFIG_KEY) else None, overrides,
                        base=recorded)
    tuned = cfg != recorded
    if not rec.truth:
        raise RecordingError(f'{rec.path}: no {rec.topic(TRUTH)} messages (the truth) in the bag')
    result = replay(rec, cfg, now)
    out = replay_metrics(rec, result)
    if view is not None:
        from insar_metrology.offline.replay_view import show_replay
        out['view'] = show_replay(rec, result, cfg, view, speed=view_speed, wait_s=view_wait_s)
    cmp = compare_estimates(rec.estimates, result.estimates)
    out.update({
        'bag': str(rec.path), 'config': str(config) if config else 'recorded',
        'overrides': list(overrides or ()), 'tuned': tuned, 'now': now,
        'recorded_seed': rec.seed, 'fused': result.fused, 'rejected': result.rejected,
        'safe_entries': result.safe_entries,
        'vs_recorded': cmp,
        'reproduces_live': (not tuned and cmp['only_reference'] == 0 and cmp['only_other'] == 0
                            and cmp['max_position_m'] <= REPRODUCE_TOL
                            and cmp['max_covariance_rel'] <= REPRODUCE_TOL),
    })
    from insar_metrology.metrics import GraphRun, graph_metrics
    live = graph_metrics(GraphRun(cfg=recorded, truth=rec.truth, estimates=rec.estimates))
    out['recorded_length_rmse_mm'] = live.get('length_rmse_mm')
    out['recorded_baseline_angle_rmse_arcsec'] = live.get('baseline_angle_rmse_arcsec')
    out['recorded_pointing_rmse_arcsec'] = live.get('pointing_rmse_arcsec')
    return out


def format_replay(m: dict) -> str:
    cmp = m['vs_recorded']
    what = f"{m['config']} config" + (f" with --set {' '.join(m['overrides'])}" if m['overrides'] else '')
    lines = [f"replay {m['bag']}: {m.get('scenario')} ({m.get('measurement_model')} model, "
             f"{m.get('filter')}), {what}, seed {m['recorded_seed']}, assembler clock {m['now']}"]
    if 'error' in m:
        lines.append(f"  {m['error']}")
    else:
        lines += [
            f"  length RMSE        {m['length_rmse_mm']:.4f} mm      (recorded {m['recorded_length_rmse_mm']:.4f} mm)",
            f"  baseline angle RMSE {m['baseline_angle_rmse_arcsec']:.4f} arcsec (recorded "
            f"{m['recorded_baseline_angle_rmse_arcsec']:.4f} arcsec; paper B's J)",
            f"  pointing RMSE      {m['pointing_rmse_arcsec']:.4f} arcsec  (recorded "
            f"{m['recorded_pointing_rmse_arcsec']:.4f} arcsec; paper A's mu, per axis)",
            f"  NEES (6 dof) in band {m['nees_fraction_in_band']:.3f} of {m['steps']} estimates; "
            f"NIS in band {m['nis_fraction_in_band']:.3f}",
        ]
    lines.append(f"  fused {m['fused']} stamps; rejected camera {m['rejected']['camera']}, laser "
                 f"{m['rejected']['laser']}; safe-state entries {m['safe_entries']}")
    lines.append(f"  vs recorded /baseline: {cmp['common']} common stamps ({cmp['only_reference']} only "
                 f"recorded, {cmp['only_other']} only replayed); max |dm| {cmp['max_position_m']:.3g} m, "
                 f"attitude {cmp['max_attitude_rad']:.3g} rad, covariance {cmp['max_covariance_rel']:.3g} "
                 f"(relative)")
    if not m['tuned']:
        lines.append('  reproduces the live estimates to 1e-9: '
                     f"{'yes' if m['reproduces_live'] else 'NO'}")
    if 'view' in m:
        v = m['view']
        lines.append(f"  view: {v['updates']} updates, {v['messages']['nis']} NIS at {v['url']}"
                     + (f", MCAP {v['mcap']}" if v['mcap'] else ''))
    return '\n'.join(lines)


#: the ``--view`` options of ``replay`` (dest -> run_replay's parameter, which holds the default)
_VIEW_OPTIONS = {'view_speed': 'view_speed', 'view_wait': 'view_wait_s'}


def _view_options(args: argparse.Namespace) -> dict[str, float]:
    """
    The ``--view`` options given (``run_replay``'s keyword arguments; not given: its defaults),
    as ``bench graph``'s mode options: given without a view (``--view``, ``--view-port``,
    ``--view-mcap``), refused (:class:`ConfigError`, ``--view-speed: only with --view``).
    """
    given = {dest: getattr(args, dest) for dest in _VIEW_OPTIONS if getattr(args, dest) is not None}
    if given and view_config(args) is None:
        raise ConfigError(f"{', '.join('--' + d.replace('_', '-') for d in given)}: only with --view")
    return {_VIEW_OPTIONS[dest]: value for dest, value in given.items()}


def _replay_cmd(args: argparse.Namespace) -> int:
    from insar_metrology.bag import BagError

    from insar_metrology.offline.dual import DualBagError, format_dual_replay, is_dual_bag, replay_dual

    try:
        view_options = _view_options(args)
        if args.namespace is None and is_dual_bag(args.bag):      # issue #16: both sides and the combiner
            if args.config or args.set or view_config(args) is not None:
                raise ConfigError('--config, --set, --view: per side on a dual-side bag (--namespace SIDE)')
            m = replay_dual(args.bag, now=args.now)
            print(json.dumps(m, indent=2) if args.json else format_dual_replay(m))
            return 0
        m = run_replay(args.bag, args.config, args.set or (), args.now, args.namespace,
                       view=view_config(args), **view_options)
    except (RecordingError, BagError, ConfigError, DualBagError) as err:
        print(f'insar-metrology replay: error: {err}', file=sys.stderr)
        return 2
    print(json.dumps(m, indent=2) if args.json else format_replay(m))
    return 0


def add_replay_command(subparsers: SubParsers) -> None:
    p = subparsers.add_parser(
        'replay', help='re-run the estimator offline on a recorded bag',
        description='Re-run the estimator core on the recorded sensor topics (bag order, '
                    'deterministic) and compare with the recorded /baseline; with --config or '
                    '--set, other filter settings against the recorded truth.')
    p.add_argument('bag', metavar='BAG', help='the bag directory (insar-metrology run --bag)')
    p.add_argument('--config', metavar='FILE',
                   help='scenario for the filter (default: the one stored in the bag); the '
                        "recording's simulation section (dt, seed, settle_s) is kept")
    p.add_argument('--set', action='append', metavar='KEY=VALUE',
                   help='override one key, e.g. filter.process_noise_scale=4 (repeatable)')
    p.add_argument('--now', choices=('stamp', 'receive'), default='stamp',
                   help="the assembler's clock: the message's stamp (default) or the recorder's "
                        'receive time')
    p.add_argument('--namespace', help="the mast's namespace (default: the only one in the bag)")
    add_view_arguments(p)
    # the --view options: None, so that one given without a view is refused (_view_options); their
    # defaults are run_replay's
    import inspect

    d = {dest: inspect.signature(run_replay).parameters[name].default for dest, name in _VIEW_OPTIONS.items()}
    p.add_argument('--view-speed', type=float, default=None, metavar='X',
                   help=f"--view: play at X times real time (default {d['view_speed']:g}; 0: as fast as possible, "
                        'every estimate)')
    p.add_argument('--view-wait', type=float, default=None, metavar='S',
                   help=f"--view: wait up to S seconds for a Foxglove client before playing (default "
                        f"{d['view_wait']:g})")
    p.add_argument('--json', action='store_true')
    p.set_defaults(func=_replay_cmd)
