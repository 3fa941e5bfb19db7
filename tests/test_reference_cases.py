"""Base cases against the published solutions and an independent solver's bus voltages."""

import numpy as np
import pandas as pd
import pytest

from tests.conftest import DATA
from twin.grid import load_case, solve

PUBLISHED = {
    # case: (losses kW, Vmin p.u., bus of Vmin)
    "case33bw": (202.68, 0.91309, 18),
    "case69": (224.99, 0.90919, 65),
    "case118zh": (1298.09, 0.86880, 77),
}
ALL_CASES = {"case33bw": "case33bw", "case69": "case69", "case118zh": "case118zh",
             "case85": str(DATA / "case85.m"), "case141": str(DATA / "case141.m")}


@pytest.mark.parametrize("case", sorted(PUBLISHED))
@pytest.mark.parametrize("method", ["radial", "newton"])
def test_base_case_matches_published_losses_and_vmin(case, method):
    loss_kw, vmin, vmin_bus = PUBLISHED[case]
    res = solve(load_case(case, base_mva=100), method=method)
    assert res.converged
    assert res.p_loss_mw * 1e3 == pytest.approx(loss_kw, abs=0.005)
    k = int(np.argmin(res.vm_pu))
    assert res.vm_pu[k] == pytest.approx(vmin, abs=5e-6)
    assert load_case(case).bus_id[k] == vmin_bus


@pytest.mark.parametrize("case", sorted(ALL_CASES))
def test_every_bus_voltage_matches_reference_within_1e_6(case):
    ref = pd.read_csv(DATA / f"vm_{case}.csv")
    net = load_case(ALL_CASES[case])
    res = solve(net)
    assert res.converged
    ours = pd.Series(res.vm_pu, index=net.bus_id)
    ang = pd.Series(res.va_deg, index=net.bus_id)
    # the reference is rounded to 6 decimals: allow that rounding plus 1e-6
    assert np.max(np.abs(ours[ref.bus].to_numpy() - ref.vm_pu.to_numpy())) <= 1e-6 + 5e-7
    assert np.max(np.abs(ang[ref.bus].to_numpy() - ref.va_degree.to_numpy())) <= 1e-5


@pytest.mark.parametrize("case", sorted(ALL_CASES))
def test_totals_match_reference_summary(case):
    summary = pd.read_csv(DATA / "summary_pandapower.csv").set_index("case").loc[case]
    net = load_case(ALL_CASES[case])
    res = solve(net)
    assert net.n_bus == summary.nbus
    assert net.n_branch == summary.nbranch_total
    assert int(net.in_service.sum()) == summary.nbranch_inservice
    assert net.p_load_mw.sum() == pytest.approx(summary.P_load_MW, rel=1e-12)
    assert net.q_load_mvar.sum() == pytest.approx(summary.Q_load_MVAr, rel=1e-9)
    assert res.p_loss_mw * 1e3 == pytest.approx(summary.P_loss_kW, rel=1e-6)
    assert res.q_loss_mvar * 1e3 == pytest.approx(summary.Q_loss_kVAr, rel=1e-6)
    assert res.slack_p_mw == pytest.approx(summary.P_slack_MW, rel=1e-7)


@pytest.mark.parametrize("case", ["case33bw", "case118zh"])
def test_rebase_to_100_mva_leaves_voltages_unchanged(case):
    a = solve(load_case(case))
    b = solve(load_case(case, base_mva=100))
    assert np.max(np.abs(a.vm_pu - b.vm_pu)) < 1e-12
    assert a.p_loss_mw == pytest.approx(b.p_loss_mw, rel=1e-10)
