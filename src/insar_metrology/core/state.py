"""
Paper A's 16-state vector (eq. 7), the one home of its layout::

    X = [x_p, y_p, z_p, x_a, y_a, z_a, m1, m1', m2, m2', ..., m5, m5']

``x = [x_p, y_p, z_p, x_a, y_a, z_a]`` is the baseline error of the still mast: position [m] in ICS
axes and attitude [rad] in OCS axes (the bias block, driven by the thermal noise ``Thr``);
``m^i, dm^i/dt`` are the amplitude and rate of the five mast modes, in the order 1st roll, 1st
yaw, 2nd roll, 2nd yaw, torsion (bending amplitudes: tip deflection [m]; torsion: tip twist [rad];
see :mod:`insar_metrology.core.mast`).  Every use of a state index goes through these names.
"""

from __future__ import annotations

__all__ = ['N_BIAS', 'N_MODES', 'STATES_PER_MODE', 'N_STATE', 'BIAS_POS', 'BIAS_ATT', 'BIAS', 'MODES',
           'MODE_AMPLITUDES', 'MODE_RATES', 'MODE_NAMES', 'mode_amplitude', 'mode_rate', 'mode_block']

N_BIAS = 6                       # still-mast baseline bias: 3 position [m] + 3 attitude [rad]
N_MODES = 5                      # 1st roll, 1st yaw, 2nd roll, 2nd yaw, torsion
STATES_PER_MODE = 2              # (amplitude, rate)
N_STATE = N_BIAS + STATES_PER_MODE * N_MODES   # 16

BIAS_POS = slice(0, 3)           # x_p, y_p, z_p [m]
BIAS_ATT = slice(3, N_BIAS)      # x_a, y_a, z_a [rad]
BIAS = slice(0, N_BIAS)          # the whole bias block x of eq. (7)
MODES = slice(N_BIAS, N_STATE)   # the ten modal states
MODE_AMPLITUDES = slice(N_BIAS, N_STATE, STATES_PER_MODE)      # m^i, i = 1..5
MODE_RATES = slice(N_BIAS + 1, N_STATE, STATES_PER_MODE)       # dm^i/dt, i = 1..5
MODE_NAMES = ('roll1', 'yaw1', 'roll2', 'yaw2', 'torsion')


def _check_mode(i: int) -> int:
    if not 0 <= int(i) < N_MODES:
        raise IndexError(f'mode index {i} outside 0..{N_MODES - 1} (0 = 1st roll, ..., 4 = torsion)')
    return int(i)


def mode_amplitude(i: int) -> int:
    """State index of the amplitude m^(i+1) of mode ``i`` (0-based: 0 = 1st roll): ``6 + 2 i``."""
    return N_BIAS + STATES_PER_MODE * _check_mode(i)


def mode_rate(i: int) -> int:
    """State index of the rate dm^(i+1)/dt of mode ``i`` (0-based): ``7 + 2 i``."""
    return N_BIAS + STATES_PER_MODE * _check_mode(i) + 1


def mode_block(i: int) -> slice:
    """The (amplitude, rate) states of mode ``i`` (0-based)."""
    return slice(mode_amplitude(i), mode_amplitude(i) + STATES_PER_MODE)
