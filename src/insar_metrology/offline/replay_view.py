"""
``replay --view``: the live Foxglove view of a replayed bag, without ROS.

The replayed estimates, the recorded truth and sensor messages, the replay's NIS and the recorded
``diagnostics`` are fed in stamp order to the same :class:`~insar_metrology.view.scene.ViewModel`
the ``visualizer`` node uses, and published by
:class:`~insar_metrology.view.server.FoxgloveView` (``foxglove-sdk`` is not ROS; it is imported
only here, when ``--view`` is given, so ``replay`` works where the ``view`` extra is missing).

Pacing: at ``speed`` times real time (sim seconds per wall second) from the first stamp, and an
update (frames, scene, errors) only every ``speed / view.rate_hz`` simulated seconds, the wall
rate of the live node; ``speed`` 0: as fast as possible, every estimate drawn (for an MCAP file).
The decisions go by the stamps only, so the same bag gives the same messages.  Before playing it
waits up to ``wait_s`` for something to watch (a Foxglove client, or the MCAP file).
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING

from insar_metrology.core.messages import FRAME_ATT, FRAME_EDM, MeasurementError, point_to_array, stamp_ns
from insar_metrology.view.config import ViewConfig

if TYPE_CHECKING:
    from insar_metrology.core.config import ScenarioConfig
    from insar_metrology.offline.replay import Recording, ReplayResult
    from insar_metrology.view.server import FoxgloveView

__all__ = ['replay_events', 'show_replay']


def replay_events(rec: Recording, result: ReplayResult) -> list[tuple[int, int, str, tuple]]:
    """
    Everything the view shows of a replay, in stamp order: ``(stamp_ns, order, kind, payload)``
    with kind 'truth' ``(m, M)``, 'led' ``(j, p)``, 'laser' ``(v,)``, 'estimate' ``(m, M, cov6)``
    (the replayed ones), 'nis' ``(nis, dof)`` and 'diagnostics' ``(values,)`` (the recorded ones,
    at their ``stamp_ns``).  Within a stamp: truth and sensors before the estimate, the estimate
    before its NIS.  Sensor messages that fail the estimator's checks are left out.
    """
    events = [(t, 0, 'truth', pose) for t, pose in rec.truth.items()]
    for kind, j, _, msg in rec.sensors:
        try:
            if kind == 'led':
                t, p = point_to_array(msg, FRAME_ATT, 'view')
                events.append((t, 1, 'led', (j, p)))
            else:
                t, v = point_to_array(msg, FRAME_EDM, 'view')
                events.append((t, 1, 'laser', (v,)))
        except MeasurementError:
            continue
    events += [(t, 2, 'estimate', est) for t, est in result.estimates.items()]
    events += [(t, 3, 'nis', nd) for t, nd in result.nis.items()]
    for _, values in rec.diagnostics:
        try:
            t = int(values.get('stamp_ns', ''))
        except ValueError:                      # not an estimator's status
            continue
        if t >= 0:
            events.append((t, 4, 'diagnostics', (values,)))
    events.sort(key=lambda e: (e[0], e[1]))
    return events


def _wait_for_watchers(view: FoxgloveView, wait_s: float) -> None:
    if view.watched() or wait_s <= 0:
        return
    print(f'[replay] waiting up to {wait_s:g} s for a Foxglove client at {view.url}', file=sys.stderr, flush=True)
    t_end = time.monotonic() + wait_s
    while not view.watched() and time.monotonic() < t_end:
        time.sleep(0.05)


def show_replay(rec: Recording, result: ReplayResult, cfg: ScenarioConfig, view_cfg: ViewConfig, *,
                speed: float = 1.0, wait_s: float = 30.0) -> dict:
    """
    Play the replay ``result`` of recording ``rec`` (scenario ``cfg``) to a Foxglove view (module
    docstring); returns what was sent: ``url``, ``updates``, ``messages`` per channel, ``mcap``.

    :raises insar_metrology.view.config.ViewError: foxglove-sdk missing, the port taken, the MCAP file.
    """
    from insar_metrology.view.scene import ViewModel, diagnostics_message, nis_message
    from insar_metrology.view.server import FoxgloveView

    if speed < 0:
        raise ValueError(f'--view-speed must be >= 0, got {speed!r}')
    model = ViewModel(cfg, view_cfg)
    spacing_ns = int(speed / view_cfg.rate_hz * 1e9)
    truth, markers, laser = {}, [None] * 3, None
    with FoxgloveView(view_cfg, name=f'insar_metrology replay {rec.path.name}') as view:
        _wait_for_watchers(view, wait_s)
        events = replay_events(rec, result)
        t0_ns, t0_wall, next_ns = (events[0][0] if events else 0), time.monotonic(), -1
        for t, _, kind, payload in events:
            if speed > 0:
                time.sleep(max(0.0, t0_wall + (t - t0_ns) * 1e-9 / speed - time.monotonic()))
            if kind == 'truth':
                truth = {t: payload}                 # only the estimate's own stamp is ever used
            elif kind == 'led':
                markers[payload[0]] = (t, payload[1])
            elif kind == 'laser':
                laser = (t, payload[0])
            elif kind == 'estimate' and t >= next_ns:
                next_ns = t + spacing_ns
                pose = truth.get(t)
                view.publish(model.update((t, *payload), None if pose is None else (t, *pose),
                                          [p[1] if p is not None and p[0] == t else None for p in markers],
                                          laser[1] if laser is not None and laser[0] == t else None))
            elif kind == 'nis' and (msg := nis_message(t, *payload)) is not None:
                view.log_json('nis', msg, t)
            elif kind == 'diagnostics':
                view.log_json('diagnostics', diagnostics_message(t, payload[0]), t)
        return {'url': view.url, 'updates': view.updates, 'messages': dict(view.messages), 'mcap': view_cfg.mcap}
