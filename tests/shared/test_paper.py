"""Why we derive the loops ourselves: the paper's Eq. (3) as printed is unstable for its Y and Z."""

import numpy as np
import pytest

from machdr.shared import machine, model
from machdr.shared.model import Drive

MCU = machine.load("mcu5x")


def paper_eq3_poles(ax, kt=1.0):
    """Poles of Eq. (3) exactly as printed (a5..a0), Table 2 parameters, Table 5 gains."""
    p, g = ax.plant, ax.gains
    den = [p.jm * p.mt,
           p.ct * p.jm + p.bm * p.mt + kt * g.kvp * p.mt,
           p.jm * p.k + p.bm * p.ct + p.ct * kt * g.kvp + kt * g.kvi * p.mt,
           p.bm * p.k + p.ct * kt * g.kvi,
           g.kpp * kt * g.kvp * p.k,
           g.kpp * kt * g.kvi * p.k]
    return np.roots(den)


@pytest.mark.parametrize("name,paper_stable", [("X", True), ("Y", False), ("Z", False)])
def test_paper_eq3_as_printed_versus_derived_model(name, paper_stable):
    ax = MCU.axes[name]
    assert bool(np.all(paper_eq3_poles(ax).real < 0)) == paper_stable
    # The model derived from Eq. (1) is stable at the same gains, for kt = 1 as for the shipped kt.
    for kt in (1.0, ax.kt):
        d = Drive.from_axis(ax).replace(kt=kt)
        assert bool(model.stable(d, ax.gains, "position"))
