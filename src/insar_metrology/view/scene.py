"""
What the live view shows, as plain numbers (numpy, no ROS, no Foxglove): the frames, the 3-D
scene and the plot messages of one update, built from the contract's messages as values.

Frames (Foxglove ``FrameTransform``: the child's origin and orientation in its parent, REP-103).
One root, ``ics``, and two trees below it, ``truth/...`` and ``estimate/...``, each the chain of
paper A (eqs 1-2) and the baseline itself::

    ics -> {tree}/att -> {tree}/led -> {tree}/ocs_chain     a, A; l, L; -D d, D   (eq. 1-2 chain)
    ics -> {tree}/ocs                                        m, M^T                (the baseline)
    {tree}/att -> {tree}/edm  (q, axes of ATT)      {tree}/led -> {tree}/occ  (u, axes of LED)

``estimate/`` is the estimator's: the published baseline (m_hat, M_hat) through the nominal
geometry (``geometry.*``), ``l, L`` from eqs (1)-(2) inverted (:func:`camera_view`).  ``truth/``
is the simulation's: the truth pose through the true geometry (the nominal one with the run's
structural errors, drawn as the sensor nodes draw them).  In both trees ``{tree}/ocs_chain``
and ``{tree}/ocs`` coincide (eqs 1-2 close); the tests check it.

Scene (Foxglove ``SceneUpdate``): the position covariance of the estimate as an ellipsoid, a
sphere primitive at m_hat whose axes are the eigenvectors of the 3 x 3 position block (ICS) and
whose semi-axes are ``k sigma_i`` (``view.ellipsoid_k``; Foxglove's own covariance display is
axis-aligned and mm on a 60 m mast would be invisible), with a legend that states k; the truth in
the same exaggerated error space (a sphere at ``m_hat + k (m - m_hat)``: inside the ellipsoid
when the error is within 1 sigma); the LED markers of both trees; the camera's field of view,
the measured lines of sight and the laser vector, in the estimator's camera frame (what it fuses);
the mast (ICS origin to the true OCS) and the two antennas.

Plots (JSON, schemas below): ``/view/errors`` the estimate against the truth at the same stamp
(position per ICS axis, length, pointing mu per OCS axis) with +-3 sigma from the published
covariance; ``/view/nis`` every fused set's NIS with its two-sided 95 % chi^2 band; and
``/view/diagnostics`` the estimator's state (``state_code`` = index in
:data:`insar_metrology.core.health.STATES`) and its numeric counters.  Display units carry their
name: mm and arcsec (output for people), stamps in ns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, Sequence

import numpy as np

from insar_metrology.core.config import ScenarioConfig
from insar_metrology.core.estimator import length_angle, length_angle_gradients
from insar_metrology.core.frames import ARCSEC, quat_from_dcm, rotvec_from_dcm
from insar_metrology.core.geometry import Geometry, camera_view
from insar_metrology.core.health import STATES
from insar_metrology.core.kalman import chi2_band_total
from insar_metrology.core.messages import FRAME_ICS
from insar_metrology.core.truth import SensorTruth, draw_structural, stream
from insar_metrology.view.config import ViewConfig

__all__ = ['ROOT_FRAME', 'TREES', 'LINKS', 'CHANNELS', 'SCHEMAS', 'NIS_PROBABILITY', 'frame_id', 'Transform',
           'Primitive', 'Entity', 'Ellipsoid', 'ViewUpdate', 'Chain', 'chain_transforms', 'covariance_ellipsoid',
           'estimate_errors', 'nis_message', 'diagnostics_message', 'ViewModel']

ROOT_FRAME = FRAME_ICS
TREES = ('truth', 'estimate')
#: the frames of each tree: child -> parent ('' = the root, ics)
LINKS = {'att': '', 'edm': 'att', 'led': 'att', 'occ': 'led', 'ocs_chain': 'led', 'ocs': ''}
#: the view's Foxglove channels (not ROS topics)
CHANNELS = {'frames': '/view/frames', 'scene': '/view/scene', 'errors': '/view/errors',
            'nis': '/view/nis', 'diagnostics': '/view/diagnostics'}
NIS_PROBABILITY = 0.95           # the NIS band: two-sided, chi^2 of the set's dof
_IDENTITY = (0.0, 0.0, 0.0, 1.0)
_MM = 1e3
_COLOR = {'truth': (0.2, 0.8, 0.3, 1.0), 'estimate': (0.25, 0.55, 1.0, 1.0),
          'covariance': (1.0, 0.55, 0.0, 0.45), 'fov': (0.7, 0.7, 0.7, 0.6), 'sight': (1.0, 0.9, 0.2, 0.9),
          'laser': (1.0, 0.2, 0.2, 0.9), 'mast': (0.85, 0.85, 0.85, 1.0), 'antenna': (0.6, 0.6, 0.65, 0.8),
          'legend': (1.0, 1.0, 1.0, 1.0)}
_MARKER_DIAMETER_M = 0.1
_ANTENNA_SIZE_M = (2.0, 0.6, 0.1)        # along-track x cross-track x normal (a display size)
_FOV_RAYS, _FOV_CIRCLE = 8, 48


def frame_id(tree: str, link: str) -> str:
    """The view's name of frame ``link`` (a key of :data:`LINKS`) in ``tree`` ('truth' or 'estimate')."""
    if tree not in TREES:
        raise ValueError(f'view frame tree {tree!r}: expected one of {TREES}')
    if link not in LINKS:
        raise ValueError(f'view frame {link!r}: expected one of {tuple(LINKS)}')
    return f'{tree}/{link}'


def _vec(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _quat(dcm_parent_from_child: np.ndarray) -> tuple[float, float, float, float]:
    q = quat_from_dcm(dcm_parent_from_child)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


@dataclass(frozen=True)
class Transform:
    """A frame in its parent: ``translation`` = the child's origin in parent axes [m], ``rotation``
    = the child's orientation in the parent, quaternion (x, y, z, w) = ``quat_from_dcm(dcm_parent_from_child)``."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


@dataclass(frozen=True)
class Primitive:
    """
    One drawn shape of an :class:`Entity`, in the entity's frame.  ``kind``: 'sphere', 'cube'
    (``position``, ``rotation`` (x y z w), ``size`` = full extent along the local axes [m]),
    'line_list', 'line_strip', 'line_loop' (``points`` [m], ``thickness`` [px, scale invariant]) or
    'text' (at ``position``, billboard, ``font_size`` [px]).  ``color``: r, g, b, a in [0, 1].
    """

    kind: str
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float, float] = _IDENTITY
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    points: tuple[tuple[float, float, float], ...] = ()
    thickness: float = 0.0
    text: str = ''
    font_size: float = 0.0


@dataclass(frozen=True)
class Entity:
    """A named group of primitives in one frame (Foxglove ``SceneEntity``); ``frame_locked``: it
    moves with its frame."""

    id: str
    frame_id: str
    stamp_ns: int
    primitives: tuple[Primitive, ...]
    metadata: tuple[tuple[str, str], ...] = ()
    frame_locked: bool = True


@dataclass(frozen=True)
class Ellipsoid:
    """
    The ``k sigma`` ellipsoid of a 3 x 3 covariance: ``center`` [m]; ``axes`` (3, 3) whose columns are
    the principal directions (a proper rotation, det +1: ``axes = dcm_parent_from_ellipsoid``);
    ``sigma`` [m] along them (ascending); ``size = 2 k sigma`` [m], the sphere primitive's extent.
    """

    center: np.ndarray
    axes: np.ndarray
    sigma: np.ndarray
    k: float

    @property
    def size(self) -> np.ndarray:
        return 2.0 * self.k * self.sigma

    @property
    def rotation(self) -> tuple[float, float, float, float]:
        """The primitive's orientation in its frame (x, y, z, w)."""
        return _quat(self.axes)


@dataclass(frozen=True)
class ViewUpdate:
    """One update of the view at an estimate's stamp: the frames, the scene entities, and the
    errors against the truth (:func:`estimate_errors`; None when no truth of that stamp is known)."""

    stamp_ns: int
    transforms: tuple[Transform, ...]
    entities: tuple[Entity, ...]
    errors: dict | None


@dataclass(frozen=True)
class Chain:
    """The fixed part of the metrology chain (paper A, fig. 2): ``a``, ``A``, ``d``, ``D``, ``q``,
    ``u`` and the markers (3, 3), LED axes."""

    a: np.ndarray
    A: np.ndarray
    d: np.ndarray
    D: np.ndarray
    q: np.ndarray
    u: np.ndarray
    markers: np.ndarray

    @classmethod
    def nominal(cls, geom: Geometry) -> 'Chain':
        """What the estimator believes (``geometry.*``)."""
        return cls(a=geom.a, A=geom.A, d=geom.d, D=geom.D, q=geom.q, u=geom.u, markers=geom.markers)

    @classmethod
    def truth(cls, cfg: ScenarioConfig) -> 'Chain':
        """The true chain of the run: the nominal geometry with the structural errors the sensor
        nodes draw (stream ``structural`` of ``simulation.seed``, :class:`SensorTruth`)."""
        geom = Geometry.from_config(cfg.geometry)
        st = SensorTruth(cfg, draw_structural(cfg, geom, stream(cfg.simulation.seed, 'structural'), 1))
        return cls(a=st.a[0], A=st.A[0], d=st.d[0], D=st.D[0], q=geom.q, u=geom.u, markers=geom.markers)


def _transform(tree: str, link: str, t: np.ndarray, R: np.ndarray | None) -> Transform:
    parent = LINKS[link]
    return Transform(parent=frame_id(tree, parent) if parent else ROOT_FRAME, child=frame_id(tree, link),
                     translation=_vec(t), rotation=_IDENTITY if R is None else _quat(R))


def _fixed_transforms(tree: str, chain: Chain) -> dict[str, Transform]:
    """The links of ``tree`` that the chain alone fixes: att (a, A), edm (q), occ (u), ocs_chain (-D d, D)."""
    return {'att': _transform(tree, 'att', chain.a, chain.A.T), 'edm': _transform(tree, 'edm', chain.q, None),
            'occ': _transform(tree, 'occ', chain.u, None),
            'ocs_chain': _transform(tree, 'ocs_chain', -(chain.D @ chain.d), chain.D)}


def chain_transforms(tree: str, chain: Chain, m: np.ndarray, M: np.ndarray,
                     fixed: Mapping[str, Transform] | None = None) -> tuple[Transform, ...]:
    """
    The frames of ``tree`` for the outboard pose ``(m, M)`` (m [m] in ICS, ``M`` = dcm_ocs_from_ics)
    through ``chain``: the order of :data:`LINKS`.  ``l, L = camera_view(...)``, so the chain
    ``ics -> att -> led -> ocs_chain`` composes to ``(m, M^T)`` exactly as eqs (1)-(2).

    :param fixed: the pose-independent links of this tree and chain, computed once (the view's cache).
    """
    fixed = _fixed_transforms(tree, chain) if fixed is None else fixed
    l, L = camera_view(m, M, chain.a, chain.A, chain.d, chain.D)
    moving = {'led': _transform(tree, 'led', l, L.T), 'ocs': _transform(tree, 'ocs', m, M.T)}
    return tuple(moving[link] if link in moving else fixed[link] for link in LINKS)


def covariance_ellipsoid(center: np.ndarray, cov: np.ndarray, k: float) -> Ellipsoid:
    """
    The ``k sigma`` ellipsoid of the 3 x 3 covariance ``cov`` [m^2] around ``center`` [m]: the
    eigen-decomposition of its symmetric part, the eigenvectors made a proper rotation (the last
    one negated if det = -1), sigma = sqrt of the eigenvalues (a negative round-off clipped to 0).

    :raises ValueError: ``cov`` is not 3 x 3 and finite, or ``k`` is not positive.
    """
    C = np.asarray(cov, dtype=float)
    if C.shape != (3, 3) or not np.all(np.isfinite(C)):
        raise ValueError(f'covariance ellipsoid: expected a finite 3 x 3 covariance, got shape {C.shape}')
    if not k > 0:
        raise ValueError(f'covariance ellipsoid: k must be > 0, got {k!r}')
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    if np.linalg.det(V) < 0:
        V = V.copy()
        V[:, 2] = -V[:, 2]
    return Ellipsoid(center=np.asarray(center, dtype=float), axes=V, sigma=np.sqrt(np.clip(w, 0.0, None)), k=float(k))


def _timestamp(t_ns: int) -> dict:
    return {'sec': int(t_ns) // 1_000_000_000, 'nsec': int(t_ns) % 1_000_000_000}


def _xyz(v: np.ndarray) -> dict:
    return {'x': float(v[0]), 'y': float(v[1]), 'z': float(v[2])}


def _with_band(out: dict, name: str, value: np.ndarray | float, sigma3: np.ndarray | float) -> None:
    as_json = _xyz if np.ndim(value) else float
    out[f'{name}'] = as_json(value)
    out[f'{name.replace("_error", "_3sigma")}'] = as_json(sigma3)
    out[f'{name.replace("_error", "_minus_3sigma")}'] = as_json(-np.asarray(sigma3))


def estimate_errors(t_ns: int, m_hat: np.ndarray, M_hat: np.ndarray, cov6: np.ndarray,
                    m: np.ndarray, M: np.ndarray) -> dict:
    """
    The ``/view/errors`` message: the published estimate ``(m_hat, M_hat, cov6)`` (the ``baseline``
    message's values, covariance in ICS axes) against the truth ``(m, M)`` of the same stamp.

    ``position_error_mm`` = m_hat - m per ICS axis, ``length_error_mm`` = |m_hat| - |m|,
    ``pointing_error_arcsec`` = mu_hat - mu per OCS axis, ``M_hat M^T = R(mu_hat - mu)`` (as
    :func:`insar_metrology.metrics.graph_metrics`); each with ``*_3sigma_*`` and ``*_minus_3sigma_*``
    from the covariance: the position block's diagonal, ``C_L Sigma_m C_L`` (paper B eq. 6) and
    the rotation block turned into OCS axes, ``M_hat Sigma_theta M_hat^T`` (the wire carries
    ``theta_ics = M^T mu``).
    """
    C = np.asarray(cov6, dtype=float)
    P = C[:3, :3]
    L_hat, _ = length_angle(m_hat)
    L_true, _ = length_angle(m)
    C_L, _ = length_angle_gradients(m_hat)
    mu = rotvec_from_dcm(M_hat @ M.T)
    C_mu = M_hat @ C[3:, 3:] @ M_hat.T
    out = {'timestamp': _timestamp(t_ns), 'stamp_ns': int(t_ns), 't_s': int(t_ns) * 1e-9}
    _with_band(out, 'position_error_mm', (m_hat - m) * _MM, 3.0 * np.sqrt(np.diag(P)) * _MM)
    _with_band(out, 'length_error_mm', float(L_hat - L_true) * _MM, 3.0 * math.sqrt(C_L @ P @ C_L) * _MM)
    _with_band(out, 'pointing_error_arcsec', mu / ARCSEC, 3.0 * np.sqrt(np.diag(C_mu)) / ARCSEC)
    return out


@lru_cache(maxsize=64)
def _nis_band(dof: int) -> tuple[float, float]:
    lo, hi = chi2_band_total(dof, 1, NIS_PROBABILITY)
    return float(lo), float(hi)


def nis_message(t_ns: int, nis: float, dof: int) -> dict | None:
    """
    The ``/view/nis`` message of one fused set: its NIS (camera + laser) and dof, and the two-sided
    :data:`NIS_PROBABILITY` band of chi^2(dof) (``core.kalman.chi2_band_total``); None for a set
    with nothing measured (dof 0) or a non-finite NIS.
    """
    if dof <= 0 or not math.isfinite(nis):
        return None
    lo, hi = _nis_band(int(dof))
    return {'timestamp': _timestamp(t_ns), 'stamp_ns': int(t_ns), 'nis': float(nis), 'dof': int(dof),
            'band_low': lo, 'band_high': hi, 'probability': NIS_PROBABILITY, 'in_band': lo <= nis <= hi}


def _number(text: str) -> int | float | str | None:
    for kind in (int, float):
        try:
            v = kind(text)
        except ValueError:
            continue
        return v if kind is int or math.isfinite(v) else None      # JSON has no inf / nan
    return text


def diagnostics_message(t_ns: int, values: Mapping[str, str]) -> dict:
    """
    The ``/view/diagnostics`` message of one estimator ``DiagnosticStatus``: ``state``,
    ``state_code`` (its index in :data:`~insar_metrology.core.health.STATES`, -1 if unknown) and
    ``values``, the key/value strings as numbers where they are numbers (non-finite ones as null),
    without ``fused_sets`` (sent on ``/view/nis``).
    """
    state = values.get('state', '')
    out = {k: _number(v) for k, v in values.items() if k not in ('state', 'fused_sets')}
    return {'timestamp': _timestamp(t_ns), 'stamp_ns': int(t_ns), 'state': state,
            'state_code': STATES.index(state) if state in STATES else -1, 'values': out}


def _number_schema() -> dict:
    return {'type': 'number'}


def _xyz_schema(doc: str) -> dict:
    return {'type': 'object', 'description': doc,
            'properties': {a: _number_schema() for a in 'xyz'}, 'required': ['x', 'y', 'z']}


def _band_schema(name: str, doc: str, vector: bool) -> dict:
    make = (lambda d: _xyz_schema(d)) if vector else (lambda d: {'type': 'number', 'description': d})
    return {name: make(doc), name.replace('_error', '_3sigma'): make(f'+3 sigma of {name}'),
            name.replace('_error', '_minus_3sigma'): make(f'-3 sigma of {name}')}


_TIME = {'timestamp': {'type': 'object', 'properties': {'sec': {'type': 'integer'}, 'nsec': {'type': 'integer'}}},
         'stamp_ns': {'type': 'integer', 'description': 'stamp of the estimate [ns]'}}
#: JSON schemas of the plot channels (Foxglove ``jsonschema``)
SCHEMAS = {
    'errors': {'title': 'insar_metrology.view.Errors', 'type': 'object', 'properties': {
        **_TIME, 't_s': {'type': 'number'},
        **_band_schema('position_error_mm', 'm_hat - m, ICS axes [mm]', True),
        **_band_schema('length_error_mm', '|m_hat| - |m| [mm]', False),
        **_band_schema('pointing_error_arcsec', 'mu_hat - mu, OCS axes [arcsec]', True)}},
    'nis': {'title': 'insar_metrology.view.Nis', 'type': 'object', 'properties': {
        **_TIME, 'nis': {'type': 'number'}, 'dof': {'type': 'integer'}, 'band_low': {'type': 'number'},
        'band_high': {'type': 'number'}, 'probability': {'type': 'number'}, 'in_band': {'type': 'boolean'}}},
    'diagnostics': {'title': 'insar_metrology.view.Diagnostics', 'type': 'object', 'properties': {
        **_TIME, 'state': {'type': 'string', 'enum': list(STATES)},
        'state_code': {'type': 'integer', 'description': 'index in ' + ', '.join(STATES)},
        'values': {'type': 'object', 'additionalProperties': True}}},
}


class ViewModel:
    """
    The view of one scenario (module docstring): the two chains, the exaggeration ``k`` and the
    camera's field of view, fixed at construction; :meth:`update` turns an estimate (and the truth
    and sensor values of the same moment) into a :class:`ViewUpdate`.

    :param cfg: the scenario of the graph (its geometry, camera, seed: the truth's structural errors).
    :param view: the view's settings (``ellipsoid_k``).
    """

    def __init__(self, cfg: ScenarioConfig, view: ViewConfig = ViewConfig()) -> None:
        geom = Geometry.from_config(cfg.geometry)
        self.chains = {'truth': Chain.truth(cfg), 'estimate': Chain.nominal(geom)}
        self._fixed = {tree: _fixed_transforms(tree, chain) for tree, chain in self.chains.items()}
        self.k = float(view.ellipsoid_k)
        self.fov_half_angle_rad = float(cfg.camera.fov_half_angle_rad)
        # nominal ranges camera -> marker j [m]: the length of the drawn lines of sight
        self.marker_range_m = np.linalg.norm(geom.l + geom.markers @ geom.L, axis=1)
        self.fov_range_m = 1.05 * float(np.linalg.norm(geom.l))
        self.legend = (f'baseline position covariance: the k-sigma ellipsoid, k = {self.k:g} '
                       f'(1 mm of sigma shows as {self.k * 1e-3:g} m); truth marker at m_hat + k (m - m_hat): '
                       'inside when the error is within 1 sigma')
        # what never moves in its frame is built once (the same tuples each update: the server
        # converts them once too)
        d = _MARKER_DIAMETER_M
        self._marker_spheres = {tree: tuple(Primitive('sphere', position=_vec(p), size=(d, d, d), color=_COLOR[tree])
                                            for p in chain.markers) for tree, chain in self.chains.items()}
        self._fov = self._fov_primitives()
        self._inboard = (Primitive('cube', size=_ANTENNA_SIZE_M, color=_COLOR['antenna']),)

    def update(self, estimate: tuple[int, np.ndarray, np.ndarray, np.ndarray],
               truth: tuple[int, np.ndarray, np.ndarray] | None = None,
               markers: Sequence[np.ndarray | None] = (), laser: np.ndarray | None = None) -> ViewUpdate:
        """
        :param estimate: ``(t_ns, m_hat, M_hat, cov6)``, the ``baseline`` message's values.
        :param truth: ``(t_ns, m, M)``, the truth pose of the same stamp, or None (not known).
        :param markers: the camera points ``(x_j, -f, y_j)`` (ATT) of the estimate's stamp per marker,
            None for a marker not seen then.
        :param laser: the laser vector v (EDM = ATT axes) [m] of the estimate's stamp, or None.
        :raises ValueError: the truth's stamp is not the estimate's.
        """
        t_ns, m_hat, M_hat, cov6 = estimate
        if truth is not None and truth[0] != t_ns:
            raise ValueError(f'view update: truth stamp {truth[0]} ns is not the estimate stamp {t_ns} ns')
        transforms = chain_transforms('estimate', self.chains['estimate'], m_hat, M_hat, self._fixed['estimate'])
        ellipsoid = covariance_ellipsoid(m_hat, np.asarray(cov6)[:3, :3], self.k)
        entities = [self._covariance_entity(t_ns, ellipsoid), self._markers_entity(t_ns, 'estimate'),
                    *self._sensor_entities(t_ns, markers, laser)]
        errors = None
        if truth is not None:
            _, m, M = truth
            transforms += chain_transforms('truth', self.chains['truth'], m, M, self._fixed['truth'])
            entities += [self._markers_entity(t_ns, 'truth'), self._truth_entity(t_ns, m, m_hat),
                         self._mast_entity(t_ns, m)]
            errors = estimate_errors(t_ns, m_hat, M_hat, cov6, m, M)
        return ViewUpdate(stamp_ns=int(t_ns), transforms=transforms, entities=tuple(entities), errors=errors)

    # ------------------------------------------------------------------ entities
    def _covariance_entity(self, t_ns: int, e: Ellipsoid) -> Entity:
        sigma_mm = ', '.join(f'{s * _MM:.4f}' for s in e.sigma)
        sphere = Primitive('sphere', position=_vec(e.center), rotation=e.rotation, size=_vec(e.size),
                           color=_COLOR['covariance'])
        legend = Primitive('text', position=_vec(e.center + np.array([0.0, 0.0, 1.0 + e.size.max()])),
                           color=_COLOR['legend'], text=f'{self.legend}\nsigma along the axes: {sigma_mm} mm',
                           font_size=14.0)
        return Entity(id='covariance', frame_id=ROOT_FRAME, stamp_ns=t_ns, primitives=(sphere, legend),
                      frame_locked=False,
                      metadata=(('k', f'{self.k:g}'), ('sigma_m', ' '.join(repr(float(s)) for s in e.sigma)),
                                ('legend', self.legend)))

    def _markers_entity(self, t_ns: int, tree: str) -> Entity:
        return Entity(id=f'{tree}/markers', frame_id=frame_id(tree, 'led'), stamp_ns=t_ns,
                      primitives=self._marker_spheres[tree])

    def _truth_entity(self, t_ns: int, m: np.ndarray, m_hat: np.ndarray) -> Entity:
        """The truth in the k-scaled error space of the ellipsoid: at ``m_hat + k (m - m_hat)``."""
        d = 2.0 * _MARKER_DIAMETER_M
        point = Primitive('sphere', position=_vec(m_hat + self.k * (m - m_hat)), size=(d, d, d),
                          color=_COLOR['truth'])
        return Entity(id='truth/error', frame_id=ROOT_FRAME, stamp_ns=t_ns, primitives=(point,),
                      frame_locked=False, metadata=(('k', f'{self.k:g}'),))

    def _mast_entity(self, t_ns: int, m: np.ndarray) -> Entity:
        mast = Primitive('line_strip', points=((0.0, 0.0, 0.0), _vec(m)), thickness=3.0, color=_COLOR['mast'])
        outboard = Primitive('cube', position=_vec(m), size=_ANTENNA_SIZE_M, color=_COLOR['antenna'])
        return Entity(id='mast', frame_id=ROOT_FRAME, stamp_ns=t_ns, primitives=(mast, outboard), frame_locked=False)

    def _fov_primitives(self) -> tuple[Primitive, ...]:
        """The field of view: a cone about ATT +y of the camera's half-angle, to beyond the LED plate."""
        R, a = self.fov_range_m, self.fov_half_angle_rad
        r = R * math.tan(a)
        phis = np.linspace(0.0, 2.0 * math.pi, _FOV_CIRCLE, endpoint=False)
        circle = tuple((float(r * math.cos(p)), R, float(r * math.sin(p))) for p in phis)
        rays = []
        for p in circle[::_FOV_CIRCLE // _FOV_RAYS]:
            rays += [(0.0, 0.0, 0.0), p]
        return (Primitive('line_list', points=tuple(rays), thickness=1.0, color=_COLOR['fov']),
                Primitive('line_loop', points=circle, thickness=1.0, color=_COLOR['fov']))

    def _sensor_entities(self, t_ns: int, markers: Sequence[np.ndarray | None],
                         laser: np.ndarray | None) -> list[Entity]:
        """Field of view and lines of sight in ``estimate/att``, the laser vector in ``estimate/edm``;
        the inboard antenna at the root."""
        sight = []
        for j, p in enumerate(markers):
            if p is not None:       # the image of l_j is -(f / l_yj) l_j: l_j points along -p
                u = -np.asarray(p, dtype=float)
                sight += [(0.0, 0.0, 0.0), _vec(self.marker_range_m[j] * u / np.linalg.norm(u))]
        att = frame_id('estimate', 'att')
        out = [Entity(id='camera/fov', frame_id=att, stamp_ns=t_ns, primitives=self._fov,
                      metadata=(('fov_half_angle_rad', repr(self.fov_half_angle_rad)),)),
               Entity(id='inboard_antenna', frame_id=ROOT_FRAME, stamp_ns=t_ns, primitives=self._inboard)]
        if sight:
            out.append(Entity(id='camera/lines_of_sight', frame_id=att, stamp_ns=t_ns, primitives=(
                Primitive('line_list', points=tuple(sight), thickness=1.5, color=_COLOR['sight']),)))
        if laser is not None:
            out.append(Entity(id='laser/vector', frame_id=frame_id('estimate', 'edm'), stamp_ns=t_ns, primitives=(
                Primitive('line_strip', points=((0.0, 0.0, 0.0), _vec(laser)), thickness=2.0, color=_COLOR['laser']),)))
        return out
