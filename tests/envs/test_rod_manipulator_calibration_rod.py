"""The Newton rod finger against the tet-FEM finger (cgraph_envs.rod_manipulator.calibration): the same load cases
applied to the simulator give the FEM's tip compliance within 5 % (docs/envs/rod_manipulator.md, "Calibration")."""

from __future__ import annotations

import numpy as np
import pytest
from cgraph_envs.rod_manipulator import calibration, stiffness
from cgraph_envs.rod_manipulator.sim import TIP_ZONE, RodManipulatorParams, finger_radius


@pytest.fixture(scope="module")
def measured() -> dict[str, float]:
    """Newton's compliance [mm/N] in each FEM load case the rod reproduces (stiffness.newton_compliances: a spring
    pulls the tip point along +y until the finger settles)."""
    return stiffness.newton_compliances(RodManipulatorParams())


def test_the_rod_follows_the_fem_profile():
    """The simulator's radius profile is the FEM's below the flange (the same finger)."""
    z = np.linspace(TIP_ZONE[1], -3.0, 500)
    assert finger_radius(z) == pytest.approx(calibration.finger_radius(z), abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("case", stiffness.FEM_CASES)
def test_newton_finger_matches_the_fem_within_5_percent(measured, case):
    """Tip (or mid-zone) compliance of the calibrated Newton finger within 5 % of the 10-node tet FEM of the same
    profile (E 3 MPa, nu 0.3), clamped at the base with the mid / tip frames free or guided as the case says."""
    assert measured[case] == pytest.approx(calibration.PRODUCTION_COMPLIANCE[case], rel=0.05)


@pytest.mark.slow
def test_newton_statics_match_the_closed_form_chain(measured):
    """The settled Newton finger has the closed-form compliance of its joint chain (the fit's model) within 1 %."""
    params = RodManipulatorParams()
    for case, value in measured.items():
        assert value == pytest.approx(stiffness.rod_compliance(params, case), rel=0.01), case
