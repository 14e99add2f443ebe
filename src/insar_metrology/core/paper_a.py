"""
Paper A's stated results (Wang, Wang & Yang 2010, section 5.2), transcribed once: reference data
for the figures, the reading study and the reproduction tests.  SI units.

The results paragraph, quoted from ``../shared/seeds/000_b37fe74df7d7f55e.txt``:

    "在给定初始条件下,由式(8)可知基线长度误差 Δm 和基线指向误差 μ 分别如图 3~图 6 所示。以长度误差
    x 向分量为例,图 3 显示估计前误差,图4显示估计后误差,由图可知未经估计的误差较大,而估计后的误差
    呈递减趋势,并最终达到稳定值(约0.2mm),说明滤波后的精度更高。图 5 和图 6 综合显示估计后三个方向
    的基线长度和指向误差,可知最终长度误差可达毫米量级(约 2 mm),指向误差可达角秒量级(约3'),满足
    基线精度确定要求。"

("Under the given initial conditions, by eq. (8), the baseline length error Δm and the baseline
pointing error μ are shown in Figs 3-6.  Taking the x component of the length error as an
example, Fig. 3 shows the error before estimation and Fig. 4 after; the error before estimation is
large, while after estimation it decreases and finally settles at a stable value (about 0.2 mm)
... Figs 5 and 6 show the baseline length and pointing errors in the three directions after
estimation: the final length error reaches the millimetre level (about 2 mm) and the pointing
error the arcsecond level (about 3").")  The text says 角秒 (arcseconds); the OCR prints a prime.
"""

from __future__ import annotations

from insar_metrology.core.frames import ARCSEC

__all__ = ['FIG4_X_ERROR_M', 'FIG5_LENGTH_ERROR_M', 'FIG6_POINTING_ERROR_RAD']

#: Fig. 4: the x component of dm after estimation settles at "约0.2mm" [m].
FIG4_X_ERROR_M = 0.2e-3
#: Fig. 5: the three components of dm after estimation, "约 2 mm" [m].
FIG5_LENGTH_ERROR_M = 2.0e-3
#: Fig. 6: the three components of mu (eq. 4) after estimation, "约3″" [rad].
FIG6_POINTING_ERROR_RAD = 3.0 * ARCSEC
