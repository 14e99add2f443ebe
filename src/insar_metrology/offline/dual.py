"""
Paper B in the loop, offline (issue #16 phase 2): a seeded dual-side run without ROS, its metrics,
the consistency evidence over many runs, and the live budget of a recorded dual-side bag
(``insar-metrology budget covariance --measurement-from BAG``).

A dual-side run (:func:`simulate_dual`), the same rules as the live graph (``config/dual_side_live.yaml``,
:func:`insar_metrology.core.config.load_dual_side_live`):

- **sides**: side ``i`` (1-based, file order) is the core :func:`~insar_metrology.core.simulation.simulate`
  of its scenario with one run and ``seed + i`` (the live graph's ``simulation.seed``; the graph is
  that simulation to 1e-14 m on the accelerated clock, README).  Its estimate per step is what the
  ``estimator`` node publishes on ``<side>/baseline``: :meth:`BaselineEstimator.output
  <insar_metrology.core.estimator.BaselineEstimator.output>` of the step's state and 16 x 16
  covariance, the 6 x 6 by :func:`insar_metrology.core.messages.baseline_covariance` (REP-103 order,
  ``[dm; M^T mu]``: a small turn of OCS in ICS axes), packed and read back as a subscriber receives
  it (:func:`~insar_metrology.core.messages.baseline_values`, ``baseline_from_values``: the
  functions the node and ``replay`` use).  Stamps ``k dt`` (k = 1 ... K).  The side's truth is the
  same output of the step's true (apparent) state: with no structural errors configured (paper A)
  it is the true pose;
- **star sensor**: the ``star_sensor`` node's rule: sample ``k`` (k = 1, 2, ...) at ``k / rate_hz``,
  ``theta ~ N(0, sigma^2 I)`` from ``default_rng([seed, STAR_SENSOR_STREAM])`` drawn in sample
  order, ``dcm_s_from_o_meas = dcm_from_rotvec(theta) dcm_s_from_o``, orientation
  ``quat_from_dcm(dcm_s_from_o_meas^T)`` (S in O), covariance ``sigma^2 I``; the true ``dcm_s_from_o``
  is the geometry file's ``s_in_o`` (through ``rotvec_from_dcm``, as ``graph/launch.py`` sets
  ``star_sensor.rotvec_s_from_o_rad``);
- **static errors**: drawn once per run, ``budget.live.draw_static(composer, static_rng(seed))``
  with :func:`insar_metrology.core.config.static_rng` = ``default_rng(SeedSequence([seed,
  STATIC_STREAM]))``, ``STATIC_STREAM = 16`` (its one home; the live graph's run report uses it too),
  in the truth only;
- **truth** per combined stamp: :func:`budget.live.truth_baseline <insar_metrology.budget.live.truth_baseline>`
  of the two sides' true poses at their paired stamps, the true ``R_OS`` and the static errors;
- **estimate**: :func:`budget.live.compose_offline <insar_metrology.budget.live.compose_offline>` of
  the two sides' estimate series (with their 6 x 6) and the attitude series: the combiner's pairing
  (side 1 the reference, ``pair_tolerance_s``), so 10 Hz with the 10 Hz star sensor.

Placement (:func:`dual_setup`): side ``i`` sits on paper B's B_i-T_i link by
:func:`budget.live.placement <insar_metrology.budget.live.placement>` with ``l = |m_nominal|`` and
``M_nominal`` of its scenario (its ``geometry.m_ics_m`` must lie along ICS +y, as paper A's does).
The static allocation defaults to paper B's Table 5 on both B-T links
(:func:`~insar_metrology.budget.allocation.paper_b_allocation`, = ``config/budget_paper_b.yaml``),
the combiner settings are the file's ``combiner:`` block (:class:`~insar_metrology.budget.live.CombinerSettings`).

Metrics (:meth:`DualRun.metrics`, ``analyze``): :func:`insar_metrology.metrics.dual_figures`, the
one definition the live run report uses too, on ``t >= settle_s`` of side 1's scenario: the
requirement figures from the RMS of the combiner's published sigma_L, sigma_J (``length_k_sigma_mm``,
``margin_length_mm``, ``requirement_holds``, ...), the RMSE and ``k x RMSE`` beside them
(``length_k_sigma_empirical_mm``, ...), the 3-D NEES of ``T_A1A2`` with the published 3 x 3
(``nees_mean``, ``nees_fraction_in_band``) and the fractions of ``L`` and ``J`` within their 3 sigma
(``inside_3sigma_fraction_length`` / ``_angle``).

Evidence (:func:`dual_evidence`): ``runs`` dual-side runs with file seeds ``seed0 + seed_step r``
(default step 2: the side seeds ``seed + 1``, ``seed + 2`` of different runs never coincide).

Live budget of a bag (:func:`bag_live_budget`): the last paired triple of ``/side1/baseline``,
``/side2/baseline`` and ``/attitude/body`` (the combiner's rule, :func:`budget.live.pair_index
<insar_metrology.budget.live.pair_index>`) gives the posterior covariances; :func:`budget.live.live_budget
<insar_metrology.budget.live.live_budget>` puts them in place of the allocation's B-T measurement
column.  Why the last triple: it is the posterior the flying system has at the end of the record
(settled; the filter's covariance is at its stable value after a few seconds), and it is the one
the combiner's last ``dual/diagnostics`` was computed from.

``analyze`` / ``replay`` of a dual-side bag (:func:`analyze_dual`, :func:`replay_dual`; the commands
take this path for a bag with ``dual/baseline`` and no ``--namespace``): each side as a single
side's recording (its namespace, its own recorded scenario ``insar_metrology.config.<side>``), and
the combiner: the recorded ``dual/baseline`` against the truth (the sides' recorded truths, the
true ``R_OS``, the static errors by :func:`static_rng` of the recorded seed) and against
:func:`budget.live.compose_offline` of the recorded (analyze) or the replayed (replay) side estimates.

SI inside (m, rad, s); mm, um and arcsec only in the metric keys and the printed text.  No ROS:
the bag is read by rosbags (:mod:`insar_metrology.bag`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from insar_metrology.budget.allocation import Allocation, load_allocation, paper_b_allocation
from insar_metrology.budget.geometry import DualSideConfig, load_dual_side
from insar_metrology.budget.live import (CombinedBaseline, CombinerSettings, Composer, SidePlacement,
                                         compose_offline, draw_static, live_budget, pair_index, placement,
                                         truth_baseline)
from insar_metrology.core.config import (STATIC_STREAM, DualSideScenario, ScenarioConfig, load_dual_side_live,
                                         static_rng)
from insar_metrology.core.frames import ARCSEC, dcm_from_rotvec, quat_from_dcm, rotvec_from_dcm
from insar_metrology.metrics import DualErrors, dual_consistency, dual_errors, dual_figures
from insar_metrology.nodes.topics import body_topic_names, topic_names

__all__ = ['STAR_SENSOR_STREAM', 'star_sensor_rng', 'DualSetup', 'dual_setup',
           'side_series', 'measured_attitude', 'DualRun', 'simulate_dual', 'DualEvidence',
           'dual_evidence', 'BagTriple', 'read_dual_bag', 'last_triple', 'bag_live_budget',
           'format_live_budget', 'check_dual_bag', 'write_dual_bag', 'recorded_dual_scenario', 'triple_composition',
           'dual_topics', 'is_dual_bag', 'DualRecording', 'read_dual_recording', 'compare_dual', 'analyze_dual',
           'format_dual_analysis', 'replay_dual', 'format_dual_replay', 'true_attitude',
           'DualBagError', 'SIDE_TOPICS', 'ATTITUDE_TOPIC']

#: the star sensor's stream number (``nodes/star_sensor.py`` ``STREAM``; a test reads it there)
STAR_SENSOR_STREAM = 100
#: the recorded topics the live budget reads (absolute names of the contract, ``msgs_spec/topics.yaml``;
#: the sides' namespaces are the dual-side file's side names, side1 and side2)
SIDE_TOPICS = {i: f"/side{i}/{topic_names()['baseline']}" for i in (1, 2)}
ATTITUDE_TOPIC = '/' + body_topic_names()['attitude_body']


class DualBagError(ValueError):
    """A dual-side bag cannot be used; the message names the bag and the topic."""


def star_sensor_rng(seed: int) -> np.random.Generator:
    """The star sensor node's noise generator, ``default_rng([seed, STAR_SENSOR_STREAM])``."""
    return np.random.default_rng([int(seed), STAR_SENSOR_STREAM])


# ---------------------------------------------------------------------------------------------
@dataclass
class DualSetup:
    """
    What a dual-side run and the combiner share: the scenario, paper B's geometry, the two side
    placements, the combiner settings, the static allocation and the :class:`Composer`.
    """

    scenario: DualSideScenario
    geometry: DualSideConfig
    placements: dict
    settings: CombinerSettings
    static: Allocation | None
    composer: Composer = field(repr=False, default=None)

    def __post_init__(self) -> None:
        if self.composer is None:
            self.composer = Composer(self.geometry, self.placements, self.static, self.settings)

    @property
    def sides(self) -> tuple[ScenarioConfig, ScenarioConfig]:
        return self.scenario.sides[0][1], self.scenario.sides[1][1]


def _side_placement(geometry: DualSideConfig, side: int, cfg: ScenarioConfig) -> SidePlacement:
    from insar_metrology.core.estimator import FilterModel

    g = FilterModel.from_config(cfg).geom
    m = np.asarray(g.m, dtype=float)
    length = float(np.linalg.norm(m))
    if abs(m[0]) > 1e-12 * length or abs(m[2]) > 1e-12 * length or m[1] <= 0:
        raise ValueError(f'{cfg.name}: geometry.m_ics_m = {tuple(m)}: a side must have its nominal '
                         'baseline along ICS +y to sit on a B-T link (budget.live.placement)')
    return placement(geometry, side, length, dcm_ocs_from_ics=np.asarray(g.M, dtype=float))


def dual_setup(scenario: DualSideScenario | str | Path, *, static: Allocation | str | Path | None = 'paper_b',
               geometry: DualSideConfig | None = None, **settings: Any) -> DualSetup:
    """
    The setup of a dual-side file (module docstring).

    :param scenario: a loaded :class:`DualSideScenario` or the path of a dual-side file.
    :param static: the static allocation: ``'paper_b'`` (default: Table 5 on both B-T links), an
        :class:`Allocation`, an allocation file, or None (no static terms).
    :param geometry: paper B's geometry (default: the dual-side file's ``geometry``).
    :param settings: :class:`CombinerSettings` fields replacing the file's (``rule='paper'``,
        ``k_sigma=2.0``).
    """
    sc = scenario if isinstance(scenario, DualSideScenario) else load_dual_side_live(scenario)
    if len(sc.sides) != 2:
        raise ValueError(f'{sc.source}: a dual-side run needs two sides, the file has {len(sc.sides)}')
    geom = load_dual_side(sc.geometry_path) if geometry is None else geometry
    places = {i: _side_placement(geom, i, cfg) for i, (_, cfg) in enumerate(sc.sides, start=1)}
    combiner = CombinerSettings.from_attributes(sc.config.combiner, **settings)
    if isinstance(static, str) and static == 'paper_b':
        alloc = paper_b_allocation()
    elif isinstance(static, (str, Path)):
        alloc = load_allocation(static)
    else:
        alloc = static
    return DualSetup(sc, geom, places, combiner, alloc)


# ---------------------------------------------------------------------------------------------
def side_series(result: Any) -> tuple[tuple, tuple]:
    """
    The estimate and the truth series of run 0 of a :class:`~insar_metrology.core.simulation.SimResult`
    (``keep_runs >= 1``), as the side's ``baseline`` topic carries them (module docstring).

    :return: ``(estimates, truth)``: ``estimates = (stamps_s (K,), m (K, 3), q_ocs_in_ics (K, 4),
        cov6 (K, 6, 6))`` (a :data:`budget.live.SideSeries`), ``truth = (m (K, 3), q (K, 4))``;
        steps k = 1 ... K.
    """
    from insar_metrology.core.estimator import BaselineEstimator
    from insar_metrology.core.messages import baseline_covariance, baseline_from_values, baseline_values

    est = BaselineEstimator(result.fm)
    K = result.steps
    t = np.asarray(result.t[1:K + 1], dtype=float)
    m_e, q_e, c_e = np.empty((K, 3)), np.empty((K, 4)), np.empty((K, 6, 6))
    m_t, q_t = np.empty((K, 3)), np.empty((K, 4))
    zero = np.zeros((16, 16))
    for j, k in enumerate(range(1, K + 1)):
        est.x, est.P = result.x_filt[k, 0], result.kept_P[k, 0]
        out = est.output()
        _, m, M, C = baseline_from_values(0, baseline_values(out, baseline_covariance(out)))
        m_e[j], q_e[j], c_e[j] = m, quat_from_dcm(M.T), C
        est.x, est.P = result.x_true[k, 0], zero
        tru = est.output()
        m_t[j], q_t[j] = tru.m, quat_from_dcm(tru.M.T)
    return (t, m_e, q_e, c_e), (m_t, q_t)


def true_attitude(geometry: DualSideConfig) -> np.ndarray:
    """The true ``dcm_s_from_o`` of the star sensor: ``dcm_from_rotvec(rotvec_from_dcm(s_in_o))``, as the launcher sets it."""
    return dcm_from_rotvec(rotvec_from_dcm(geometry.s_in_o.dcm_child_from_parent()))


def measured_attitude(geometry: DualSideConfig, rate_hz: float, sigma_rad: float, seed: int,
                      duration_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The star sensor's samples k = 1 ... floor(duration rate) (module docstring):
    ``(stamps_s (n,), q_os_xyzw (n, 4), cov3 (n, 3, 3))`` (a :data:`budget.live.AttitudeSeries`).
    """
    s_from_o = true_attitude(geometry)
    n = int(math.floor(duration_s * rate_hz + 1e-9))
    rng = star_sensor_rng(seed)
    period_ns = int(round(1e9 / rate_hz))
    stamps = np.array([k * period_ns * 1e-9 for k in range(1, n + 1)])
    q = np.empty((n, 4))
    for k in range(n):
        theta = sigma_rad * rng.standard_normal(3)
        q[k] = quat_from_dcm((dcm_from_rotvec(theta) @ s_from_o).T)
    cov = np.broadcast_to(sigma_rad ** 2 * np.eye(3), (n, 3, 3)).copy()
    return stamps, q, cov


# ---------------------------------------------------------------------------------------------
@dataclass
class DualRun:
    """
    One seeded dual-side run (:func:`simulate_dual`).  Arrays per combined output (n,).

    :ivar seed: the run's (file) seed; ``side_seeds`` the sides' (seed + i).
    :ivar t: output stamps [s] (side 1's); ``outputs`` the :class:`CombinedBaseline` list.
    :ivar b_hat, cov: ``T_A1A2`` [m] (n, 3) and its covariance [m^2] (n, 3, 3), O axes.
    :ivar b_true: the true ``T_A1A2`` (n, 3); ``static_errors`` (42,) [m, rad] the run's draw.
    :ivar series: the inputs of the composition: ``{'side1': SideSeries, 'side2': ..., 'attitude': ...}``
        and the sides' truths ``'truth1'``, ``'truth2'`` (m, q).
    :ivar settle_s: the settle time of the metrics (side 1's ``simulation.settle_s``).
    """

    seed: int
    side_seeds: tuple[int, int]
    t: np.ndarray
    outputs: list
    b_hat: np.ndarray
    cov: np.ndarray
    b_true: np.ndarray
    static_errors: np.ndarray
    series: dict
    settle_s: float
    settings: CombinerSettings

    @property
    def length_m(self) -> np.ndarray:
        return np.array([o.length_m for o in self.outputs])

    @property
    def angle_rad(self) -> np.ndarray:
        return np.array([o.angle_rad for o in self.outputs])

    @property
    def sigma_length_m(self) -> np.ndarray:
        return np.array([o.sigma_length_m for o in self.outputs])

    @property
    def sigma_angle_rad(self) -> np.ndarray:
        return np.array([o.sigma_angle_rad for o in self.outputs])

    def errors(self) -> DualErrors:
        """:func:`insar_metrology.metrics.dual_errors` of the run (per output)."""
        return dual_errors(self.t, self.b_hat, self.cov, self.sigma_length_m, self.sigma_angle_rad,
                           self.b_true, self.settle_s)

    def metrics(self) -> dict:
        """:func:`insar_metrology.metrics.dual_figures` of the run, its seeds and ``static_seed``."""
        st = self.settings
        out = dual_figures(self.t, self.b_hat, self.cov, self.sigma_length_m, self.sigma_angle_rad, self.b_true,
                           self.settle_s, st.k_sigma, st.requirement_length_m, st.requirement_angle_rad)
        out.update(seed=self.seed, side_seeds=list(self.side_seeds), static_seed=[self.seed, STATIC_STREAM])
        return out


def simulate_dual(setup: DualSetup | DualSideScenario | str | Path, seed: int | None = None,
                  duration_s: float | None = None) -> DualRun:
    """
    One seeded dual-side run without ROS (module docstring).

    :param setup: a :class:`DualSetup` (or what :func:`dual_setup` takes).
    :param seed: the run's seed (default: the file's ``seed``); side i runs ``seed + i``, the star
        sensor ``seed``, the static errors :func:`static_rng` of ``seed``.
    :param duration_s: default: the sides' ``simulation.duration_s``.
    """
    from insar_metrology.core.simulation import simulate

    st = setup if isinstance(setup, DualSetup) else dual_setup(setup)
    sc = st.scenario
    seed = int(sc.config.seed if seed is None else seed)
    cfg1, cfg2 = st.sides
    duration = float(cfg1.simulation.duration_s if duration_s is None else duration_s)
    series, truths, seeds = {}, {}, []
    for i, cfg in ((1, cfg1), (2, cfg2)):
        seeds.append(seed + i)
        res = simulate(cfg, runs=1, seed=seed + i, duration_s=duration, keep_runs=1)
        series[f'side{i}'], truths[i] = side_series(res)
    star = sc.config.star_sensor
    att = measured_attitude(st.geometry, star.rate_hz, star.sigma_rad, seed, duration)
    series['attitude'] = att
    static_errors = draw_static(st.composer, static_rng(seed))
    outputs = compose_offline(st.geometry, st.placements, st.static, st.settings, series['side1'],
                              series['side2'], att)
    q_true = quat_from_dcm(true_attitude(st.geometry).T)
    index = {i: {float(t): k for k, t in enumerate(series[f'side{i}'][0])} for i in (1, 2)}
    b_true = np.empty((len(outputs), 3))
    for n, o in enumerate(outputs):
        k1, k2 = index[1][o.stamps_s[0]], index[2][o.stamps_s[1]]
        b_true[n] = truth_baseline(st.composer, (truths[1][0][k1], truths[1][1][k1]),
                                   (truths[2][0][k2], truths[2][1][k2]), q_true, static_errors)
    series['truth1'], series['truth2'] = truths[1], truths[2]
    return DualRun(seed=seed, side_seeds=tuple(seeds), t=np.array([o.stamp_s for o in outputs]), outputs=outputs,
                   b_hat=np.array([o.baseline_o_m for o in outputs]).reshape(-1, 3),
                   cov=np.array([o.covariance_o_m2 for o in outputs]).reshape(-1, 3, 3), b_true=b_true,
                   static_errors=static_errors, series=series, settle_s=float(cfg1.simulation.settle_s),
                   settings=st.settings)


# ---------------------------------------------------------------------------------------------
@dataclass
class DualEvidence:
    """
    The consistency evidence over ``runs`` seeded dual-side runs (:func:`dual_evidence`).

    :ivar seeds: the runs' file seeds.
    :ivar nees: (runs, n) 3-D NEES of the settled outputs (the same stamps in every run).
    :ivar length_in, angle_in: (runs, n) bool, ``|L_hat - L| <= 3 sigma_L`` (and J).
    :ivar metrics: :meth:`DualRun.metrics` of each run.
    """

    seeds: list
    duration_s: float
    settle_s: float
    nees: np.ndarray
    length_in: np.ndarray
    angle_in: np.ndarray
    metrics: list

    def summary(self, probability_mean: float = 0.99, probability_step: float = 0.95) -> dict:
        """
        ``nees_mean`` (over runs x settled outputs) with the two-sided ``probability_mean`` band of
        chi^2(3 runs) / runs (``nees_mean_band``: one chi^2(3) per run; conservative, because a
        run's time average of correlated chi^2(3) values has at most the variance of one), the
        fraction of settled stamps whose run-averaged NEES lies in the ``probability_step`` band
        chi^2(3 runs) / runs (``nees_step_fraction_in_band``), and, pooled over runs x settled
        outputs, :func:`insar_metrology.metrics.dual_consistency` (the fraction of single NEES values
        in the 95 % chi^2(3) band, ``inside_3sigma_fraction_length`` / ``_angle``).
        """
        from insar_metrology.core.kalman import chi2_band

        runs = self.nees.shape[0]
        lo, hi = chi2_band(3, runs, probability_mean)
        slo, shi = chi2_band(3, runs, probability_step)
        avg = self.nees.mean(axis=0)
        return {
            'runs': runs, 'outputs_per_run': int(self.nees.shape[1]), 'duration_s': self.duration_s,
            'settle_s': self.settle_s, 'seeds': [self.seeds[0], self.seeds[-1]],
            # pooled over runs x settled outputs, the one definition of a run's figures
            **dual_consistency(self.nees, self.length_in, self.angle_in),
            'nees_mean_band': [float(lo), float(hi)], 'nees_mean_band_probability': probability_mean,
            'nees_step_fraction_in_band': float(np.mean((avg >= slo) & (avg <= shi))),
            'nees_step_band': [float(slo), float(shi)], 'nees_step_band_probability': probability_step,
            'length_rmse_mm': float(np.sqrt(np.mean([m['length_rmse_mm'] ** 2 for m in self.metrics]))),
            'angle_rmse_arcsec': float(np.sqrt(np.mean([m['angle_rmse_arcsec'] ** 2 for m in self.metrics]))),
        }


def dual_evidence(setup: DualSetup | DualSideScenario | str | Path, runs: int = 50, duration_s: float | None = None,
                  seed0: int | None = None, seed_step: int = 2) -> DualEvidence:
    """
    ``runs`` seeded dual-side runs (:func:`simulate_dual`) with seeds ``seed0 + seed_step r``
    (default ``seed0``: the file's seed), their NEES and 3-sigma indicators on the settled outputs.
    """
    if runs < 1 or seed_step < 2:
        raise ValueError(f'runs must be >= 1 and seed_step >= 2 (sides run seed + 1, seed + 2), got {runs}, {seed_step}')
    st = setup if isinstance(setup, DualSetup) else dual_setup(setup)
    seed0 = int(st.scenario.config.seed if seed0 is None else seed0)
    seeds = [seed0 + seed_step * r for r in range(runs)]
    nees, l_in, j_in, mets = [], [], [], []
    settle = duration = None
    for s in seeds:
        run = simulate_dual(st, s, duration_s)
        e = run.errors()
        keep = e.settled
        settle, duration = run.settle_s, float(run.t[-1]) if run.t.size else 0.0
        nees.append(e.nees[keep])
        l_in.append(e.inside_length[keep])
        j_in.append(e.inside_angle[keep])
        mets.append(run.metrics())
    return DualEvidence(seeds=seeds, duration_s=duration, settle_s=settle, nees=np.array(nees),
                        length_in=np.array(l_in), angle_in=np.array(j_in), metrics=mets)


# ---------------------------------------------------------------------------------------------
# a recorded dual-side bag
@dataclass
class BagTriple:
    """The recorded inputs of the combiner: the two sides' series and the attitude series."""

    path: Path
    side1: tuple
    side2: tuple
    attitude: tuple
    counts: dict


def check_dual_bag(bag: str | Path) -> Path:
    """
    Refuse a bag that cannot be read as it was recorded, before reading it: not a directory, no
    or an unreadable ``metadata.yaml``, or damaged (:func:`insar_metrology.bag.verify.verify_bag`,
    the check ``analyze`` and ``replay`` make: CRCs, framing, missing segments, metadata against
    the segments).  Changes nothing.

    :raises DualBagError: one line naming the bag and the first problem, with the commands that
        list the damage and recover what is readable.
    """
    from insar_metrology.bag import BagError
    from insar_metrology.bag.layout import read_metadata
    from insar_metrology.bag.verify import verify_bag

    path = Path(bag)
    if not path.is_dir():
        raise DualBagError(f'{path}: not a directory (expected a rosbag2 bag directory)')
    tools = (f'`insar-metrology bag verify {path}` lists the damage, `insar-metrology bag salvage {path}` '
             'recovers what is readable')
    try:
        if read_metadata(path) is None:
            raise DualBagError(f'{path}: not a rosbag2 bag (no metadata.yaml; an unclosed recording can be '
                               f'recovered with `insar-metrology bag salvage {path}`)')
        report = verify_bag(path)
    except BagError as err:
        raise DualBagError(f'{path}: damaged bag: {err}; {tools}') from None
    if not report.ok:
        more = len(report.all_problems()) - 1
        also = f' (and {more} more problem(s))' if more else ''
        raise DualBagError(f'{path}: damaged bag: {report.first_problem()}{also}; {tools}')
    return path


def read_dual_bag(bag: str | Path, *, verify: bool = True) -> BagTriple:
    """
    ``/side1/baseline``, ``/side2/baseline`` (``PoseWithCovarianceStamped``: ``(stamps_s, m, q, cov6)``)
    and ``/attitude/body`` (``Imu``: ``(stamps_s, q_os, cov3)``) of a bag, read with the project's
    reader (rosbags, no ROS) and converted by :mod:`insar_metrology.core.messages`.

    :param verify: check the bag first (:func:`check_dual_bag`; False: the caller did).
    :raises DualBagError: not a bag, unreadable, damaged, or a topic missing (naming the bag and the topic).
    """
    from insar_metrology.bag import BagError, read_messages
    from insar_metrology.bag.decode import decode_message
    from insar_metrology.bag.layout import read_metadata
    from insar_metrology.core.messages import MeasurementError, msg_to_baseline, stamp_ns

    path = Path(bag)
    if verify:
        check_dual_bag(path)
    if not path.is_dir():
        raise DualBagError(f'{path}: not a directory (expected a rosbag2 bag directory)')
    try:
        if read_metadata(path) is None:
            raise DualBagError(f'{path}: not a rosbag2 bag (no metadata.yaml)')
        wanted = {SIDE_TOPICS[1]: [], SIDE_TOPICS[2]: [], ATTITUDE_TOPIC: []}
        counts: dict[str, int] = {}
        for bm in read_messages(path):
            counts[bm.topic] = counts.get(bm.topic, 0) + 1
            if bm.topic not in wanted:
                continue
            msg = decode_message(bm)
            if bm.topic == ATTITUDE_TOPIC:
                o = msg.orientation
                wanted[bm.topic].append((stamp_ns(msg.header.stamp) * 1e-9, np.array([o.x, o.y, o.z, o.w]),
                                         np.asarray(msg.orientation_covariance, dtype=float).reshape(3, 3)))
            else:
                try:
                    t_ns, m, M, C = msg_to_baseline(msg)
                except MeasurementError as err:
                    raise DualBagError(f'{path}: {bm.topic}: {err}') from None
                wanted[bm.topic].append((t_ns * 1e-9, m, quat_from_dcm(M.T), C))
    except BagError as err:
        raise DualBagError(f'{path}: {err}') from None
    for topic, rows in wanted.items():
        if not rows:
            raise DualBagError(f'{path}: no {topic} messages in the bag (the live budget needs '
                               f'{", ".join(wanted)}; topics: {", ".join(sorted(counts)) or "none"})')

    def cols(rows):
        rows = sorted(rows, key=lambda r: r[0])
        return tuple(np.array([r[c] for r in rows]) for c in range(len(rows[0])))

    return BagTriple(path, cols(wanted[SIDE_TOPICS[1]]), cols(wanted[SIDE_TOPICS[2]]), cols(wanted[ATTITUDE_TOPIC]),
                     counts)


def last_triple(rec: BagTriple, tolerance_s: float) -> tuple[int, int, int]:
    """
    Indices ``(k1, k2, ka)`` of the last side-1 estimate that pairs (:func:`budget.live.pair_index`)
    with a side-2 estimate and an attitude sample.

    :raises DualBagError: no triple pairs within ``tolerance_s``.
    """
    s2, sa = list(rec.side2[0]), list(rec.attitude[0])
    for k1 in range(len(rec.side1[0]) - 1, -1, -1):
        idx = pair_index(float(rec.side1[0][k1]), s2, sa, tolerance_s)
        if idx is not None:
            return k1, idx[0], idx[1]
    raise DualBagError(f'{rec.path}: no {SIDE_TOPICS[1]} / {SIDE_TOPICS[2]} / {ATTITUDE_TOPIC} triple within '
                       f'{tolerance_s:g} s')


def bag_live_budget(bag: str | Path, setup: DualSetup, *, verify: bool = True) -> tuple[Any, dict]:
    """
    The live budget of a recorded dual-side run (module docstring): ``(LiveBudget, info)`` with
    ``info`` the bag, the triple's stamps and the message counts.

    :param verify: check the bag first (:func:`check_dual_bag`; False: the caller did).
    :raises DualBagError: the bag is not usable (:func:`read_dual_bag`), or no triple pairs.
    """
    rec = read_dual_bag(bag, verify=verify)
    k1, k2, ka = last_triple(rec, setup.settings.pair_tolerance_s)
    triple = ((rec.side1[1][k1], rec.side1[2][k1]), (rec.side2[1][k2], rec.side2[2][k2]), rec.attitude[1][ka])
    lb = live_budget(setup.geometry, setup.placements, setup.static, setup.settings, rec.side1[3][k1],
                     rec.side2[3][k2], rec.attitude[2][ka], at=triple)         # where the combiner evaluates it
    nominal = live_budget(setup.geometry, setup.placements, setup.static, setup.settings, rec.side1[3][k1],
                          rec.side2[3][k2], rec.attitude[2][ka])               # at the nominal poses
    at = triple_composition(rec, setup)
    info = {'bag': str(rec.path), 'posterior': 'last paired triple',
            'stamps_s': [float(rec.side1[0][k1]), float(rec.side2[0][k2]), float(rec.attitude[0][ka])],
            'messages': {t: rec.counts.get(t, 0) for t in (SIDE_TOPICS[1], SIDE_TOPICS[2], ATTITUDE_TOPIC)},
            'at_triple': {'sigma_length_mm': at.sigma_length_m * 1e3, 'sigma_angle_arcsec': at.sigma_angle_rad / ARCSEC,
                          'length_k_sigma_mm': lb.k_sigma * at.sigma_length_m * 1e3,
                          'angle_k_sigma_arcsec': lb.k_sigma * at.sigma_angle_rad / ARCSEC,
                          'margin_length_mm': at.margin_length_m * 1e3,
                          'margin_angle_arcsec': at.margin_angle_rad / ARCSEC,
                          'nominal_vs_triple_rel': [nominal.sigma_length_m / at.sigma_length_m - 1.0,
                                                    nominal.sigma_angle_rad / at.sigma_angle_rad - 1.0]}}
    return lb, info


def format_live_budget(lb: Any, info: dict, description: str) -> str:
    """The text ``budget covariance --measurement-from BAG`` prints."""
    s = lb.summary()
    k = s['k_sigma']
    st = info['stamps_s']
    lines = [f"live budget: B-T measurement from the estimators' posterior covariance ({info['bag']}, "
             f"{info['posterior']} at t = {st[0]:.3f} s), rule {s['rule']} ({description})",
             f"  baseline length error: {s['length_k_sigma_mm']:.4f} mm ({k} sigma), 3 sigma "
             f"{s['length_3sigma_mm']:.4f} mm; allocation (paper B Table 5: 300 um / 50 arcsec, 3 sigma) "
             f"{s['allocation_length_k_sigma_mm']:.4f} mm",
             f"  baseline angle error : {s['angle_k_sigma_arcsec']:.4f} arcsec ({k} sigma), 3 sigma "
             f"{s['angle_3sigma_arcsec']:.4f} arcsec; allocation {s['allocation_angle_k_sigma_arcsec']:.4f} arcsec",
             f"  requirement {s['requirement_length_mm']:g} mm / {s['requirement_angle_arcsec']:g} arcsec at {k} sigma: "
             f"{'holds' if s['holds'] else 'does NOT hold'}; margin length {s['margin_length_mm']:+.4f} mm, "
             f"angle {s['margin_angle_arcsec']:+.4f} arcsec",
             '  B-T measurement, 3 sigma (X Y Z um, Jx Jy Jz arcsec):']
    for side in ('side1', 'side2'):
        for what, key in (('estimator ', 'measurement_3sigma_um_arcsec'),
                          ('allocation', 'allocation_measurement_3sigma_um_arcsec')):
            v = s[key][side]
            lines.append(f'    {side} {what} ' + ' '.join(f'{x:8.2f}' for x in v))
    a = info.get('at_triple')
    if a:
        lines.append(f"  at the triple's recorded poses (what the combiner publishes): {a['length_k_sigma_mm']:.4f} mm, "
                     f"{a['angle_k_sigma_arcsec']:.4f} arcsec ({k} sigma); nominal / recorded - 1: "
                     f"{a['nominal_vs_triple_rel'][0]:.2g} (L), {a['nominal_vs_triple_rel'][1]:.2g} (J)")
    lines.append(f'  contributions ({k} sigma): {"length [mm]":>14}{"angle [arcsec]":>16}')
    for name, (cl, cj) in s['contributions_k_sigma_mm_arcsec'].items():
        lines.append(f'    {name:<24}{cl:>12.4f}{cj:>16.4f}')
    return '\n'.join(lines)


# ---------------------------------------------------------------------------------------------
def _ns(t_s: float) -> int:
    return int(round(float(t_s) * 1e9))


def write_dual_bag(path: str | Path, run: DualRun, *, custom_data: dict | None = None) -> Path:
    """
    Write the combiner's inputs of an offline run as the live graph records them, with the project's
    bag writer (:class:`~insar_metrology.bag.SegmentedBagWriter`, MCAP): ``/side1/baseline`` and
    ``/side2/baseline`` (``geometry_msgs/msg/PoseWithCovarianceStamped``, frame ``ics``: ``m_hat``,
    the orientation of OCS in ICS, the 6 x 6 row-major) and ``/attitude/body`` (``sensor_msgs/msg/Imu``,
    frame ``o``: orientation of S in O, ``orientation_covariance``, rates and accelerations marked
    not provided), receive time = stamp.  For tests and for ``budget covariance --measurement-from``
    before the live graph records.
    """
    from insar_metrology.bag import SegmentedBagWriter, TopicSpec, TypeResolver
    from insar_metrology.bag.decode import jazzy_typestore

    store = jazzy_typestore()
    T = store.types
    pose_t, imu_t = 'geometry_msgs/msg/PoseWithCovarianceStamped', 'sensor_msgs/msg/Imu'
    resolver = TypeResolver()

    def spec(name: str, msgtype: str) -> TopicSpec:
        d, _ = resolver.resolve(msgtype)
        return TopicSpec(name, msgtype, d.msgdef, d.rihs01)

    def header(t_ns: int, frame: str):
        return T['std_msgs/msg/Header'](T['builtin_interfaces/msg/Time'](t_ns // 1_000_000_000,
                                                                          t_ns % 1_000_000_000), frame)

    def quat(q):
        return T['geometry_msgs/msg/Quaternion'](*(float(v) for v in q))

    rows = []
    with SegmentedBagWriter(path, custom_data=custom_data) as w:
        handles = {i: w.add_topic(spec(SIDE_TOPICS[i], pose_t)) for i in (1, 2)}
        h_att = w.add_topic(spec(ATTITUDE_TOPIC, imu_t))
        for i in (1, 2):
            t, m, q, c = run.series[f'side{i}']
            for k in range(len(t)):
                t_ns = _ns(t[k])
                msg = T[pose_t](header(t_ns, 'ics'), T['geometry_msgs/msg/PoseWithCovariance'](
                    T['geometry_msgs/msg/Pose'](T['geometry_msgs/msg/Point'](*(float(v) for v in m[k])), quat(q[k])),
                    np.asarray(c[k], dtype=np.float64).reshape(36).copy()))
                rows.append((t_ns, i, handles[i], bytes(store.serialize_cdr(msg, pose_t))))
        t, q, c = run.series['attitude']
        zero3 = T['geometry_msgs/msg/Vector3'](0.0, 0.0, 0.0)
        not_given = np.zeros(9)
        not_given[0] = -1.0
        for k in range(len(t)):
            t_ns = _ns(t[k])
            msg = T[imu_t](header(t_ns, 'o'), quat(q[k]), np.asarray(c[k], dtype=np.float64).reshape(9).copy(),
                           zero3, not_given.copy(), zero3, not_given.copy())
            rows.append((t_ns, 3, h_att, bytes(store.serialize_cdr(msg, imu_t))))
        for t_ns, _, h, data in sorted(rows, key=lambda r: (r[0], r[1])):
            w.write(h, t_ns, data)
    return Path(path)


def recorded_dual_scenario(bag: str | Path) -> DualSideScenario | None:
    """
    The dual-side scenario a live recording stores (``graph.launch.dual_custom_data``: its
    ``insar_metrology.config`` YAML ``{dual_side_live: ..., geometry: <path>, sides: {...}}``),
    validated; None when the bag stores none or a single side's scenario.

    :raises ConfigError: the stored scenario is invalid (naming the bag's metadata and the key).
    :raises DualBagError: an unreadable ``metadata.yaml``.
    """
    from insar_metrology.bag import BagError
    from insar_metrology.bag.layout import CONFIG_KEY, read_metadata
    from insar_metrology.core.config import DualSideLiveConfig
    from insar_metrology.core.configtools import ConfigError, from_mapping, parse_yaml

    try:
        info = read_metadata(Path(bag))
    except BagError as err:
        raise DualBagError(f'{Path(bag)}: damaged bag: {err}; `insar-metrology bag salvage {Path(bag)}` rebuilds '
                           'metadata.yaml from the segment files') from None
    text = ((info or {}).get('custom_data') or {}).get(CONFIG_KEY)
    if not text:
        return None
    source = f'{Path(bag)}/metadata.yaml custom_data {CONFIG_KEY}'
    data = parse_yaml(text)
    if not isinstance(data, dict) or 'dual_side_live' not in data:
        return None
    try:
        top = from_mapping(DualSideLiveConfig, data['dual_side_live'], source=source)
        sides = tuple((str(name), from_mapping(ScenarioConfig, m, source=f'{source}: sides.{name}'))
                      for name, m in (data.get('sides') or {}).items())
    except (TypeError, AttributeError) as err:
        raise ConfigError(f'{source}: {err}') from None
    geometry = str(data.get('geometry', ''))
    if not Path(geometry).is_file():
        raise ConfigError(f'{source}: geometry: {geometry}: no such file (pass the dual-side file with --live-config)')
    return DualSideScenario(config=top, sides=sides, geometry_path=geometry, source=source)


def triple_composition(rec: BagTriple, setup: DualSetup) -> CombinedBaseline:
    """
    The combiner's composition (:meth:`budget.live.Composer.compose`) of the last paired triple of
    ``rec``: the sigma_L, sigma_J the combiner publishes for it (at the recorded poses and attitude,
    where :func:`budget.live.live_budget` takes the nominal ones).
    """
    k1, k2, ka = last_triple(rec, setup.settings.pair_tolerance_s)
    s1 = (rec.side1[1][k1], rec.side1[2][k1], rec.side1[3][k1])
    s2 = (rec.side2[1][k2], rec.side2[2][k2], rec.side2[3][k2])
    return setup.composer.compose(s1, s2, (rec.attitude[1][ka], rec.attitude[2][ka]),
                                  (float(rec.side1[0][k1]), float(rec.side2[0][k2]), float(rec.attitude[0][ka])))


# ---------------------------------------------------------------------------------------------
# analyze / replay of a dual-side recording
def dual_topics() -> dict[str, str]:
    """The combiner's recorded topics (absolute): ``dual_baseline``, ``dual_diagnostics`` (the contract's names)."""
    from insar_metrology.nodes.topics import body_topic_names, dual_side_topic_names

    names = {**dual_side_topic_names(), **body_topic_names()}
    return {k: '/' + names[k].lstrip('/') for k in ('dual_baseline', 'dual_diagnostics')}


def is_dual_bag(bag: str | Path) -> bool:
    """Whether a bag holds a dual-side recording (the combiner's ``dual/baseline`` topic)."""
    from insar_metrology.bag.layout import read_metadata

    try:
        info = read_metadata(Path(bag))
    except Exception:  # noqa: BLE001 - not a bag: the single-side tools say why
        return False
    topics = {e['topic_metadata']['name'] for e in (info or {}).get('topics_with_message_count') or []}
    return dual_topics()['dual_baseline'] in topics


@dataclass
class DualRecording:
    """
    The combiner's side of a dual-side recording.

    :ivar inputs: the recorded combiner inputs (:class:`BagTriple`).
    :ivar outputs: stamp [ns] -> ``(T_A1A2 [m] (3,), its 3 x 3 [m^2])`` of ``dual/baseline``.
    :ivar diagnostics: ``(receive_ns, {key: value})`` of every ``baseline_combiner`` status.
    :ivar truth: side -> stamp [ns] -> ``(m, M)`` (``<side>/truth/outboard_pose``).
    """

    inputs: BagTriple
    outputs: dict
    diagnostics: list
    truth: dict


def read_dual_recording(bag: str | Path, *, verify: bool = True) -> DualRecording:
    """
    :func:`read_dual_bag` and the combiner's outputs, its diagnostics and the sides' truths.

    :param verify: check the bag first (:func:`check_dual_bag`; False: the caller did).
    """
    from insar_metrology.bag import BagError, read_messages
    from insar_metrology.bag.decode import decode_message
    from insar_metrology.core.messages import MeasurementError, msg_to_baseline, msg_to_pose
    from insar_metrology.nodes.topics import topic_names

    inputs = read_dual_bag(bag, verify=verify)
    names = dual_topics()
    truth_topic = {f'/side{i}/{topic_names()["truth_pose"]}': i for i in (1, 2)}
    outputs, diagnostics, truth = {}, [], {1: {}, 2: {}}
    try:
        for bm in read_messages(Path(bag)):
            if bm.topic == names['dual_baseline']:
                t, b, _, C = msg_to_baseline(decode_message(bm))
                outputs[t] = (b, C[:3, :3].copy())
            elif bm.topic == names['dual_diagnostics']:
                for st in decode_message(bm).status:
                    diagnostics.append((bm.stamp_ns, {kv.key: kv.value for kv in st.values}))
            elif bm.topic in truth_topic:
                t, m, M = msg_to_pose(decode_message(bm), bm.topic)
                truth[truth_topic[bm.topic]][t] = (m, M)
    except (BagError, MeasurementError) as err:
        raise DualBagError(f'{Path(bag)}: {err}') from None
    if not outputs:
        raise DualBagError(f'{Path(bag)}: no {names["dual_baseline"]} messages in the bag (the combiner\'s output)')
    return DualRecording(inputs, outputs, diagnostics, truth)


def _series_of(estimates: dict) -> tuple:
    """``stamp_ns -> (m, M, cov6)`` (replay's map) -> a :data:`budget.live.SideSeries` in stamp order."""
    ts = sorted(estimates)
    return (np.array([t * 1e-9 for t in ts]), np.array([estimates[t][0] for t in ts]),
            np.array([quat_from_dcm(estimates[t][1].T) for t in ts]), np.array([estimates[t][2] for t in ts]))


def compare_dual(recorded: dict, composed: Sequence[CombinedBaseline]) -> dict:
    """
    ``dual/baseline`` as recorded against compositions (stamp [ns] of side 1 matched exactly):
    counts, the largest |position| difference [m] and covariance difference (relative to the
    largest |entry| of the recorded one).
    """
    other = {_ns(o.stamp_s): o for o in composed}
    common = sorted(set(recorded) & set(other))
    dp = dc = 0.0
    for t in common:
        b, C = recorded[t]
        dp = max(dp, float(np.abs(b - other[t].baseline_o_m).max()))
        dc = max(dc, float(np.abs(C - other[t].covariance_o_m2).max() / np.abs(C).max()))
    return {'common': len(common), 'only_recorded': len(set(recorded) - set(other)),
            'only_composed': len(set(other) - set(recorded)), 'max_position_m': dp, 'max_covariance_rel': dc}


def _recorded_setup(bag: str | Path, live_config: str | Path | None = None) -> tuple[DualSetup, str]:
    from insar_metrology.core.resources import config_path

    if live_config is not None:
        return dual_setup(live_config), str(live_config)
    sc = recorded_dual_scenario(bag)
    if sc is not None:
        return dual_setup(sc), 'recorded in the bag'
    return dual_setup(config_path('dual_side_live.yaml')), 'config/dual_side_live.yaml'


def _truth_topics_text() -> str:
    """The sides' truth topics, for messages."""
    return ', '.join(f'/side{i}/{topic_names()["truth_pose"]}' for i in (1, 2))


def analyze_dual(bag: str | Path, out: str | Path | None = None, *, live_config: str | Path | None = None,
                 plots: bool = True) -> dict:
    """
    ``analyze`` of a dual-side recording: each side as a single side's bag (its namespace, its own
    recorded scenario: :func:`insar_metrology.offline.analysis.analyze_bag`), and the dual block:
    the figures of the recorded ``dual/baseline`` against the truth
    (:func:`insar_metrology.metrics.dual_figures`; the published sigma_L, sigma_J from each output's
    3 x 3; the truth from the sides' recorded truths, the true ``R_OS`` and the run's static errors
    drawn by :func:`~insar_metrology.core.config.static_rng` of the recorded seed), the last
    ``baseline_combiner`` status, and the recorded output against :func:`budget.live.compose_offline`
    of the recorded side estimates
    (``vs_composition``).
    """
    from insar_metrology.core.estimator import length_angle_gradients
    from insar_metrology.offline.analysis import analyze_bag

    setup, source = _recorded_setup(bag, live_config)
    names = setup.scenario.side_names
    outdir = Path(out) if out is not None else Path(bag).parent / f'{Path(bag).name}_analysis'
    sides = {name: analyze_bag(bag, outdir / name, namespace=name, plots=plots) for name in names}
    rec = read_dual_recording(bag, verify=False)        # analyze_bag verified it (load_recording)
    composed = compose_offline(setup.geometry, setup.placements, setup.static, setup.settings,
                               rec.inputs.side1, rec.inputs.side2, rec.inputs.attitude)
    by_stamp = {_ns(o.stamp_s): o for o in composed}
    seed = setup.scenario.config.seed
    static_errors = draw_static(setup.composer, static_rng(seed))
    q_true = quat_from_dcm(true_attitude(setup.geometry).T)
    rows = []
    for t in sorted(rec.outputs):
        o = by_stamp.get(t)
        if o is None:
            continue
        t2 = _ns(o.stamps_s[1])
        if t not in rec.truth[1] or t2 not in rec.truth[2]:
            continue
        (m1, M1), (m2, M2) = rec.truth[1][t], rec.truth[2][t2]
        b_true = truth_baseline(setup.composer, (m1, quat_from_dcm(M1.T)), (m2, quat_from_dcm(M2.T)), q_true,
                                static_errors)
        b, C = rec.outputs[t]
        c_l, c_j = length_angle_gradients(b)
        rows.append((t * 1e-9, b, C, math.sqrt(max(c_l @ C @ c_l, 0.0)), math.sqrt(max(c_j @ C @ c_j, 0.0)), b_true))
    if not rows:
        raise DualBagError(f'{Path(bag)}: no {dual_topics()["dual_baseline"]} output could be aligned with the '
                           f'sides\' truths ({_truth_topics_text()})')
    t, b, C, sL, sJ, bt = (np.array([r[k] for r in rows]) for k in range(6))
    st = setup.settings
    dual = dual_figures(t, b, C, sL, sJ, bt, setup.sides[0].simulation.settle_s, st.k_sigma, st.requirement_length_m,
                        st.requirement_angle_rad)
    last = next((v for _, v in reversed(rec.diagnostics) if 'state' in v), None)
    dual.update(seed=seed, static_seed=[int(seed), STATIC_STREAM], dual_side_config=source,
                vs_composition=compare_dual(rec.outputs, composed),
                final_state=None if last is None else last['state'],
                last_diagnostics=None if last is None else {k: last[k] for k in (
                    'length_m', 'sigma_length_m', 'margin_length_m', 'angle_rad', 'sigma_angle_rad', 'margin_angle_rad')
                    if k in last})
    return {'bag': str(bag), 'sides': sides, 'dual': dual}


def format_dual_analysis(m: dict) -> str:
    """The text ``analyze`` prints for a dual-side bag: each side's block, then the dual one."""
    from insar_metrology.offline.analysis import format_metrics

    lines = []
    for name, s in m['sides'].items():
        lines.append(f'[{name}] ' + format_metrics(s))
    d = m['dual']
    cmp = d['vs_composition']
    k = d['k_sigma']
    lines += [f"[dual] {m['bag']}: dual/baseline against the truth (seed {d['seed']}, static errors by "
              f"static_rng(seed)), t >= {d['settle_s']:g} s, {d['settled_steps']} of {d['steps']} outputs",
              f"  length             {k:g} sigma {d['length_k_sigma_mm']:.4f} mm (RMS published sigma); RMSE "
              f"{d['length_rmse_mm']:.4f} mm, {k:g} x RMSE {d['length_k_sigma_empirical_mm']:.4f} mm",
              f"  angle J            {k:g} sigma {d['angle_k_sigma_arcsec']:.4f} arcsec (RMS published sigma); RMSE "
              f"{d['angle_rmse_arcsec']:.4f} arcsec, {k:g} x RMSE {d['angle_k_sigma_empirical_arcsec']:.4f} arcsec",
              f"  requirement        {d['requirement_length_mm']:g} mm / {d['requirement_angle_arcsec']:g} arcsec at "
              f"{k:g} sigma: {'holds' if d['requirement_holds'] else 'does NOT hold'}; margin "
              f"{d['margin_length_mm']:+.4f} mm, {d['margin_angle_arcsec']:+.4f} arcsec",
              f"  NEES (3 dof)       mean {d['nees_mean']:.3f}, in band {d['nees_fraction_in_band']:.3f}; inside "
              f"3 sigma: L {d['inside_3sigma_fraction_length']:.3f}, J {d['inside_3sigma_fraction_angle']:.3f}",
              f"  vs composition     {cmp['common']} common stamps ({cmp['only_recorded']} only recorded, "
              f"{cmp['only_composed']} only composed); max |db| {cmp['max_position_m']:.3g} m, covariance "
              f"{cmp['max_covariance_rel']:.3g} (relative)",
              f"  final state        {d['final_state']}"]
    return '\n'.join(lines)


def replay_dual(bag: str | Path, *, live_config: str | Path | None = None, now: str = 'stamp') -> dict:
    """
    ``replay`` of a dual-side recording: both sides' estimators re-run offline on their recorded
    sensor topics (:func:`insar_metrology.offline.replay.replay`, each with its recorded scenario),
    then the combiner (:func:`budget.live.compose_offline`) on the replayed estimates and the
    recorded attitude; compared with the recorded ``<side>/baseline`` and ``dual/baseline``.
    """
    from insar_metrology.offline.replay import REPRODUCE_TOL, compare_estimates, load_recording, recorded_config, replay

    setup, source = _recorded_setup(bag, live_config)
    series, sides = {}, {}
    for i, name in enumerate(setup.scenario.side_names, start=1):
        rec = load_recording(bag, name)
        res = replay(rec, recorded_config(rec), now)
        cmp = compare_estimates(rec.estimates, res.estimates)
        sides[name] = {'fused': res.fused, 'rejected': res.rejected, 'vs_recorded': cmp,
                       'reproduces_live': (cmp['only_reference'] == 0 and cmp['only_other'] == 0
                                           and cmp['max_position_m'] <= REPRODUCE_TOL
                                           and cmp['max_covariance_rel'] <= REPRODUCE_TOL)}
        series[i] = _series_of(res.estimates)
    drec = read_dual_recording(bag, verify=False)       # load_recording verified it
    composed = compose_offline(setup.geometry, setup.placements, setup.static, setup.settings, series[1], series[2],
                               drec.inputs.attitude)
    cmp = compare_dual(drec.outputs, composed)
    ok = (cmp['only_recorded'] == 0 and cmp['only_composed'] == 0 and cmp['max_position_m'] <= REPRODUCE_TOL
          and cmp['max_covariance_rel'] <= REPRODUCE_TOL)
    return {'bag': str(bag), 'dual_side_config': source, 'now': now, 'sides': sides,
            'dual': {'outputs': len(composed), 'vs_recorded': cmp, 'reproduces_live': ok}}


def format_dual_replay(m: dict) -> str:
    """The text ``replay`` prints for a dual-side bag."""
    lines = [f"replay {m['bag']}: both sides' estimators and the combiner, offline (assembler clock {m['now']})"]
    for name, s in m['sides'].items():
        c = s['vs_recorded']
        lines.append(f"  {name}: fused {s['fused']} stamps; vs recorded /{name}/baseline: {c['common']} common, max "
                     f"|dm| {c['max_position_m']:.3g} m, covariance {c['max_covariance_rel']:.3g}; reproduces "
                     f"the live estimates to 1e-9: {'yes' if s['reproduces_live'] else 'NO'}")
    d = m['dual']
    c = d['vs_recorded']
    lines.append(f"  dual: {d['outputs']} composed; vs recorded dual/baseline: {c['common']} common stamps "
                 f"({c['only_recorded']} only recorded, {c['only_composed']} only replayed); max |db| "
                 f"{c['max_position_m']:.3g} m, covariance {c['max_covariance_rel']:.3g} (relative); reproduces the "
                 f"live dual baseline to 1e-9: {'yes' if d['reproduces_live'] else 'NO'}")
    return '\n'.join(lines)
