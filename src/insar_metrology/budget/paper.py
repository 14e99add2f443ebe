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


# -- Figures 5-6 (section 4): the install-angle sweep, the features the text names ------------------
# The figures themselves are images (not in the seed text); these are the numbers the text states,
# each with the sentence it comes from.  Locations [deg] are B-to-S install angles swept from -90 to
# 90 deg one axis at a time ("三轴角度分别在 -90° 到 90° 条件下"), the other two at 1 deg.
PAPER_FIG5_6 = dict(
    sweep_range_deg=(-90.0, 90.0),
    nominal_install_deg=1.0,
    length_y_max_um_per_deg=0.044,     # fig. 5, the Y-axis length sensitivity maximum, um/(deg)
    length_x_min_at_deg=2.6,           # fig. 5, X-axis length sensitivity minimum
    length_z_min_at_deg=1.6,           # fig. 5, Z-axis length sensitivity minimum
    angle_x_peak_at_deg=1.9,           # fig. 6, X-axis angle sensitivity peak
    angle_y_valley_at_deg=10.7,        # fig. 6, Y-axis angle sensitivity valley nearer zero
    angle_z_valley_at_deg=25.2,        # fig. 6, Z-axis angle sensitivity valley nearer zero
    # verbatim substrings of the seed text (its LaTeX included); tests check them against the seed
    quotes=dict(
        sweep='计算了基线测量系统相对星本体系三轴角度分别在 -90° 到 90° 条件下基线角度灵敏度、基线长度灵敏度的数值,'
              '并将最大、最小值标注在图上',
        length_y_max='Y 轴灵敏度最大为 $0.044 \\mu\\text{m}/(^\\circ)$,低于 X 轴 Z 轴灵敏度最小值,其他角度处更是差出数个量级。',
        length_xz_min='X, Z 轴最小值在 2.6° 与 1.6° 处,且角度越靠近两端灵敏度越大',
        length_1deg='因此考虑基线长度误差较小的情况下, 1° 的安装角度是较为合适的。',
        angle_peak_valleys='X 轴灵敏度峰值在 1.9° 位置, Y, Z 轴则是灵敏度谷值更靠近零点,分别为 10.7° 和 25.2°',
        angle_orders='很明显 X 轴角度灵敏度比其他两轴高一到两个量级,这也能说明为什么在三轴均为 1° 时 X 轴角度灵敏度'
                     '比另外两轴大一个数量级。',
        synthesis='为反演出最佳安装角度,将不同灵敏度数据代入基线角度误差求解过程中,根据计算得到的误差选择更优的三轴角度。'
                  '很显然,灵敏度在各自的谷值处基线角度误差最小。越靠近 $\\pm 90^\\circ$, X 轴角度越小,但实际安装的俯仰角'
                  '不可能这么大,应当在满足安装约束的前提下选择灵敏度尽量小的角度位置。',
    ),
)
__all__ += ['PAPER_FIG5_6']
