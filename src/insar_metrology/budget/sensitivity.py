"""
The 84 sensitivities (paper B section 4) and their display units.

Inside, sensitivities are SI: ``dL/dx`` in [m/m] and [m/rad], ``dJ/dx`` in [rad/m] and [rad/rad].
At the edge (tables, JSON, docs) they are in the paper's units: um/um, um/arcsec, arcsec/um and
arcsec/arcsec.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from insar_metrology.core.frames import ARCSEC
from insar_metrology.budget.geometry import DOFS, LINK_LABELS, N_DOF

__all__ = ['ARCSEC', 'UM', 'OUTPUTS', 'SensitivityRow', 'display_factors', 'to_display', 'rows',
           'format_tables', 'to_csv']

UM = 1e-6                               # [m] per um
OUTPUTS = ('length', 'angle')
_OUT_UNIT = {'length': ('um', UM), 'angle': ('arcsec', ARCSEC)}
_IN_UNIT = {'position': ('um', UM), 'angle': ('arcsec', ARCSEC)}


def display_factors() -> np.ndarray:
    """Factors, shape (2, 42), that turn SI sensitivities into the paper's display units."""
    f = np.empty((2, N_DOF))
    for o, name in enumerate(OUTPUTS):
        out_scale = _OUT_UNIT[name][1]
        for d in DOFS:
            f[o, d.index] = _IN_UNIT[d.kind][1] / out_scale
    return f


def to_display(sens_si: np.ndarray) -> np.ndarray:
    """SI sensitivities (2, 42) -> paper units (um/um, um/arcsec, arcsec/um, arcsec/arcsec)."""
    return np.asarray(sens_si) * display_factors()


def unit_of(output: str, kind: str) -> str:
    """Display unit string, e.g. ``unit_of('angle', 'position') == 'arcsec/um'``."""
    return f'{_OUT_UNIT[output][0]}/{_IN_UNIT[kind][0]}'


@dataclass(frozen=True)
class SensitivityRow:
    """One sensitivity in display units: ``value`` is signed (d output / d parameter)."""

    output: str
    link: str
    parameter: str
    value: float
    unit: str

    def as_dict(self) -> dict:
        return dict(output=self.output, link=self.link, parameter=self.parameter,
                    value=self.value, unit=self.unit)


def rows(sens_si: np.ndarray) -> list[SensitivityRow]:
    """All 84 sensitivities in display units, per output, sorted by descending magnitude."""
    disp = to_display(sens_si)
    out = []
    for o, name in enumerate(OUTPUTS):
        group = [SensitivityRow(name, d.link, d.parameter, float(disp[o, d.index]), unit_of(name, d.kind))
                 for d in DOFS]
        # the paper's order: position parameters then angle parameters, each descending
        for kind in ('position', 'angle'):
            sel = [r for r in group if (r.parameter.startswith('J')) == (kind == 'angle')]
            out.extend(sorted(sel, key=lambda r: -abs(r.value)))
    return out


def format_tables(sens_si: np.ndarray, reference: dict | None = None) -> str:
    """
    The paper's Tables 3 and 4: per output, position and angle parameters sorted by descending
    ``|value|``.  With ``reference`` (``{(output, link, parameter): value}``) a paper column is added.
    """
    lines = []
    title = {'length': 'Baseline length error sensitivity (paper Table 3)',
             'angle': 'Baseline angle error sensitivity (paper Table 4)'}
    all_rows = rows(sens_si)
    for name in OUTPUTS:
        lines.append(title[name])
        for kind in ('position', 'angle'):
            sel = [r for r in all_rows if r.output == name and r.parameter.startswith('J') == (kind == 'angle')]
            unit = sel[0].unit
            head = f'  {"link":<14}{"param":<7}{"value [" + unit + "]":>24}'
            if reference is not None:
                head += f'{"paper |value|":>16}'
            lines.append(f'  {kind} parameters')
            lines.append(head)
            for r in sel:
                line = f'  {LINK_LABELS[r.link] + " " + r.link:<14}{r.parameter:<7}{r.value:>24.6g}'
                if reference is not None:
                    ref = reference.get((r.output, r.link, r.parameter))
                    line += f'{ref:>16.6g}' if ref is not None else f'{"-":>16}'
                lines.append(line)
        lines.append('')
    return '\n'.join(lines)


def to_csv(sens_si: np.ndarray) -> str:
    """CSV text: ``output,link,parameter,value,unit`` (display units, signed)."""
    out = ['output,link,parameter,value,unit']
    for r in rows(sens_si):
        out.append(f'{r.output},{r.link},{r.parameter},{r.value:.12g},{r.unit}')
    return '\n'.join(out) + '\n'
