"""
Paper B's published figures (Bao et al. 2024), transcribed from the seed text.

Tables 3 and 4 give the magnitudes of all 84 sensitivities for an arm distance of 120 m with the
B-to-S install angles all 1 deg; the units are the paper's (um/um, um/arcsec, arcsec/um,
arcsec/arcsec).  Table 5 is the (partial) error allocation of B1-T1, 3-sigma values.  These are the
*reference* values for the side-by-side in ``docs/budget.md`` and the tests; nothing here is computed.
"""

from __future__ import annotations

__all__ = ['TABLE3_LENGTH', 'TABLE4_ANGLE', 'PAPER_SENSITIVITIES', 'TABLE5_B1_T1',
           'PAPER_MC_LENGTH_MM', 'PAPER_MC_ANGLE_ARCSEC', 'PAPER_CONFIDENCE', 'PAPER_SAMPLES']


def _parse(text: str) -> dict[tuple[str, str], float]:
    out = {}
    for line in text.strip().splitlines():
        link, param, value = line.split()
        out[(link, param)] = float(value)
    return out


# Table 3, baseline length: position parameters [um/um], then angle parameters [um/arcsec].
TABLE3_LENGTH = _parse("""
T2-A2' Y 0.99997
S-B2 Y 0.99997
S-B1 Y 0.99997
B2-T2 Y 0.99981
B1-T1 Y 0.99952
T1-A1' Y 0.99907
A2'-A2 Y 0.84282
A1'-A1 Y 0.82441
A1'-A1 Z 0.56572
A2'-A2 Z 0.53789
T1-A1' X 0.03462
T1-A1' Z 0.02575
B1-T1 X 0.02575
A2'-A2 X 0.01787
A1'-A1 X 0.01763
B1-T1 Z 0.01733
B2-T2 Z 0.01696
B2-T2 X 0.00915
S-B1 X 0.00830
S-B2 X 0.00830
T2-A2' Z 0.00823
S-B1 Z 0.00034
S-B2 Z 0.00034
T2-A2' X 0.00027
S-B2 Jx 14.05334
S-B1 Jx 13.96452
S-B1 Jz 11.15213
S-B2 Jz 6.34367
B2-T2 Jx 3.24361
B2-T2 Jz 2.43246
B1-T1 Jz 2.3323
B1-T1 Jx 1.54868
T1-A1' Jx 0.81109
T2-A2' Jx 0.79978
S-B1 Jy 0.36101
S-B2 Jy 0.13182
B2-T2 Jy 0.03989
T2-A2' Jz 0.02014
T2-A2' Jy 0.01434
T1-A1' Jy 0.01415
B1-T1 Jy 0.01367
T1-A1' Jz 0.00806
""")

# Table 4, baseline angle: position parameters [arcsec/um], then angle parameters [arcsec/arcsec].
TABLE4_ANGLE = _parse("""
B1-T1 Z 0.001653
B2-T2 Z 0.001653
S-B1 Z 0.001652
T1-A1' Z 0.001652
S-B2 Z 0.001652
T2-A2' Z 0.001652
A2'-A2 Z 0.001394
A1'-A1 Z 0.001363
A1'-A1 Y 0.000935
A2'-A2 Y 0.000889
S-B1 X 0.000057
S-B2 X 0.000057
T2-A2' X 0.000043
T1-A1' Y 0.000041
B2-T2 Y 0.000029
B1-T1 X 0.000028
B2-T2 X 0.000028
B1-T1 Y 0.000027
A1'-A1 X 0.000015
T2-A2' Y 0.000015
T1-A1' X 0.000014
A2'-A2 X 0.000014
S-B1 Y 0.000001
S-B2 Y 0.000001
S-B2 Jx 0.50261
S-B1 Jx 0.48961
S-B2 Jz 0.01741
S-B1 Jz 0.01694
S-B2 Jy 0.00754
S-B1 Jy 0.00754
B1-T1 Jx 0.00464
B2-T2 Jy 0.00411
B1-T1 Jy 0.00406
B2-T2 Jx 0.00339
T2-A2' Jx 0.00058
T1-A1' Jx 0.00054
B2-T2 Jz 0.00013
T2-A2' Jz 0.00002
B1-T1 Jz 0.00001
T1-A1' Jy 0.00001
T2-A2' Jy 0.00001
T1-A1' Jz 0.00000
""")

#: ``{(output, link, parameter): |sensitivity|}`` in display units, all 84 entries.
PAPER_SENSITIVITIES = {('length',) + k: v for k, v in TABLE3_LENGTH.items()}
PAPER_SENSITIVITIES.update({('angle',) + k: v for k, v in TABLE4_ANGLE.items()})
assert len(PAPER_SENSITIVITIES) == 84

#: Table 5 (B1-T1), 3-sigma: source -> (X, Y, Z [um], Ax, Ay, Az [arcsec]).
TABLE5_B1_T1 = {
    'calibration': (50.0, 50.0, 50.0, 5.0, 5.0, 5.0),
    'measurement': (300.0, 300.0, 300.0, 50.0, 50.0, 50.0),
    'thermal': (100.0, 30.0, 100.0, 3.0, 10.0, 3.0),
    'drift': (5.0, 10.0, 0.0, 0.0, 0.0, 0.0),
}
PAPER_MC_LENGTH_MM = 0.8591       # baseline length error, 1.6 sigma (section 5)
PAPER_MC_ANGLE_ARCSEC = 1.8022    # baseline angle error, 1.6 sigma
PAPER_CONFIDENCE = 1.6
PAPER_SAMPLES = 2000
