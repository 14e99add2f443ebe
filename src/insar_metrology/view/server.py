"""
The view on the wire: a Foxglove WebSocket server (``foxglove-sdk``, the ``view`` extra; the only
module of the package that imports it) and, optionally, an MCAP file of the same channels.

Channels (:data:`~insar_metrology.view.scene.CHANNELS`): ``/view/frames`` (``foxglove.FrameTransforms``),
``/view/scene`` (``foxglove.SceneUpdate``), both protobuf as the SDK encodes them, and the JSON
plot channels ``/view/errors``, ``/view/nis``, ``/view/diagnostics`` with their JSON schemas
(:data:`~insar_metrology.view.scene.SCHEMAS`).  Every message is logged with its stamp as the log
time, and the server, which advertises the ``time`` capability, broadcasts the stamp of every
update as its time: Foxglove's clock follows the graph's (sim time when accelerated).  The server
and the MCAP writer share one private ``foxglove.Context``, so two views in one process do not
see each other's channels.  Importing this module without foxglove-sdk raises
:class:`~insar_metrology.view.config.ViewError` (the ``view`` extra is missing).
"""

from __future__ import annotations

import json
import math
from typing import Iterable

from insar_metrology.view.config import ViewConfig, ViewError
from insar_metrology.view.scene import CHANNELS, SCHEMAS, Entity, Primitive, Transform, ViewUpdate

try:
    import foxglove
    from foxglove import channels as fg_channels
    from foxglove import messages as fg
    from foxglove.websocket import Capability
except ImportError as err:        # the commands print it (a ConfigError) instead of a traceback
    raise ViewError("the live view needs foxglove-sdk: pip install 'insar_metrology[view]' "
                    f'({err})') from None

__all__ = ['FoxgloveView', 'ViewError', 'SUBPROTOCOL', 'frame_transforms', 'scene_entity']

#: the WebSocket subprotocol of the SDK's server (Foxglove's ws-protocol v1 under the SDK's name)
SUBPROTOCOL = 'foxglove.sdk.v1'
_LINE_TYPES = {'line_list': fg.LinePrimitiveLineType.LineList, 'line_strip': fg.LinePrimitiveLineType.LineStrip,
               'line_loop': fg.LinePrimitiveLineType.LineLoop}


def _time(t_ns: int) -> fg.Timestamp:
    return fg.Timestamp(sec=int(t_ns) // 1_000_000_000, nsec=int(t_ns) % 1_000_000_000)


def _v3(v: tuple[float, float, float]) -> fg.Vector3:
    return fg.Vector3(x=v[0], y=v[1], z=v[2])


def _pose(p: Primitive) -> fg.Pose:
    q = p.rotation
    return fg.Pose(position=_v3(p.position), orientation=fg.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def _color(c: tuple[float, float, float, float]) -> fg.Color:
    return fg.Color(r=c[0], g=c[1], b=c[2], a=c[3])


def frame_transforms(transforms: Iterable[Transform], t_ns: int) -> fg.FrameTransforms:
    """:class:`Transform` values -> ``foxglove.FrameTransforms`` stamped ``t_ns``."""
    stamp = _time(t_ns)
    return fg.FrameTransforms(transforms=[
        fg.FrameTransform(timestamp=stamp, parent_frame_id=t.parent, child_frame_id=t.child,
                          translation=_v3(t.translation),
                          rotation=fg.Quaternion(x=t.rotation[0], y=t.rotation[1], z=t.rotation[2], w=t.rotation[3]))
        for t in transforms])


def _primitives(e: Entity) -> dict[str, list]:
    """The Foxglove primitives of ``e`` by kind (``spheres``, ``cubes``, ``lines``, ``texts``)."""
    spheres, cubes, lines, texts = [], [], [], []
    for p in e.primitives:
        if p.kind == 'sphere':
            spheres.append(fg.SpherePrimitive(pose=_pose(p), size=_v3(p.size), color=_color(p.color)))
        elif p.kind == 'cube':
            cubes.append(fg.CubePrimitive(pose=_pose(p), size=_v3(p.size), color=_color(p.color)))
        elif p.kind in _LINE_TYPES:
            lines.append(fg.LinePrimitive(type=_LINE_TYPES[p.kind], pose=_pose(p), thickness=p.thickness,
                                          scale_invariant=True, color=_color(p.color),
                                          points=[fg.Point3(x=x, y=y, z=z) for x, y, z in p.points]))
        elif p.kind == 'text':
            texts.append(fg.TextPrimitive(pose=_pose(p), billboard=True, font_size=p.font_size,
                                          scale_invariant=True, color=_color(p.color), text=p.text))
        else:
            raise ValueError(f'scene entity {e.id!r}: unknown primitive kind {p.kind!r}')
    return {'spheres': spheres, 'cubes': cubes, 'lines': lines, 'texts': texts}


def scene_entity(e: Entity, cache: dict | None = None) -> fg.SceneEntity:
    """
    An :class:`Entity` -> ``foxglove.SceneEntity`` (its primitives by kind).

    :param cache: converted primitives by the identity of the entity's ``primitives`` tuple (the
        view model hands the same tuple for what does not move): converted once.
    """
    if cache is None:
        prims = _primitives(e)
    else:
        hit = cache.get(id(e.primitives))
        if hit is None or hit[0] is not e.primitives:
            hit = cache[id(e.primitives)] = (e.primitives, _primitives(e))   # keeps the tuple: ids stay unique
        prims = hit[1]
    return fg.SceneEntity(timestamp=_time(e.stamp_ns), frame_id=e.frame_id, id=e.id, frame_locked=e.frame_locked,
                          metadata=[fg.KeyValuePair(key=k, value=v) for k, v in e.metadata], **prims)


def _finite_json(value: object) -> object:
    """``value`` with every non-finite float as None (JSON has no inf / nan)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_json(v) for v in value]
    return value


class FoxgloveView:
    """
    The Foxglove server (and MCAP file) of one view (module docstring); a context manager.

    :param cfg: host, port (0: any free port; :attr:`port` says which), MCAP path ('' none).
    :param name: the server's name, shown by Foxglove.
    """

    def __init__(self, cfg: ViewConfig = ViewConfig(), *, name: str = 'insar_metrology') -> None:
        self.cfg = cfg
        self.context = foxglove.Context()
        self.mcap = None
        self.server = None
        try:
            self.server = foxglove.start_server(name=name, host=cfg.host, port=cfg.port, context=self.context,
                                                capabilities=[Capability.Time])
        except RuntimeError as err:
            raise ViewError(f'cannot serve the Foxglove view on {cfg.host}:{cfg.port}: {err} (choose another '
                            'with view.port / --view-port; 0: any free port)') from None
        try:
            if cfg.mcap:
                try:
                    self.mcap = foxglove.open_mcap(cfg.mcap, allow_overwrite=True, context=self.context)
                except (OSError, RuntimeError) as err:
                    raise ViewError(f'cannot write the view to MCAP file {cfg.mcap} (view.mcap / --view-mcap): '
                                    f'{err}') from None
            ctx = self.context
            self.frames = fg_channels.FrameTransformsChannel(CHANNELS['frames'], context=ctx)
            self.scene = fg_channels.SceneUpdateChannel(CHANNELS['scene'], context=ctx)
            self.plots = {key: foxglove.Channel(CHANNELS[key], schema=SCHEMAS[key], context=ctx)
                          for key in ('errors', 'nis', 'diagnostics')}
        except BaseException:
            self.close()
            raise
        self.updates = 0
        self.messages = dict.fromkeys(CHANNELS, 0)
        self._converted: dict = {}

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return self.server.port

    @property
    def url(self) -> str:
        """``ws://host:port``: what to open in Foxglove (Open connection -> Foxglove WebSocket)."""
        return f'ws://{self.cfg.host}:{self.port}'

    def watched(self) -> set[str]:
        """The channel keys that something receives (a subscribed client, the MCAP file): the rest need not be built."""
        chans = {'frames': self.frames, 'scene': self.scene, **self.plots}
        return {key for key, ch in chans.items() if ch.has_sinks()}

    def publish(self, update: ViewUpdate) -> None:
        """Log one :class:`ViewUpdate` (frames, scene, errors if any) at its stamp and broadcast the time."""
        t = update.stamp_ns
        self.frames.log(frame_transforms(update.transforms, t), log_time=t)
        self.scene.log(fg.SceneUpdate(entities=[scene_entity(e, self._converted) for e in update.entities]),
                       log_time=t)
        self.messages['frames'] += 1
        self.messages['scene'] += 1
        if update.errors is not None:
            self.log_json('errors', update.errors, t)
        self.server.broadcast_time(t)
        self.updates += 1

    def log_json(self, key: str, message: dict, t_ns: int) -> None:
        """Log ``message`` on the plot channel ``key`` ('errors', 'nis', 'diagnostics') at ``t_ns``."""
        try:
            text = json.dumps(message, allow_nan=False)
        except ValueError:                  # a non-finite float somewhere: null it
            text = json.dumps(_finite_json(message), allow_nan=False)
        self.plots[key].log(text.encode(), log_time=int(t_ns))
        self.messages[key] += 1

    def close(self) -> None:
        """Stop the server and finish the MCAP file (idempotent)."""
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> 'FoxgloveView':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
