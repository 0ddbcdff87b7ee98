"""`shaketable campaign --inner paper,retuned`: the retuned inner loop repeats the main cases
only, and its runs are reported apart from the paper's tables and acceptance."""

from __future__ import annotations

from controller.campaign import build_method_cases
from controller.campaign_cli import _inner_md, with_inner_loops


def test_retuned_cases_repeat_the_main_cases_only():
    scales = {"elcentro": 1.0}
    cases = build_method_cases(["elcentro"], [0.0], ["comp"], scales, 1000.0, None, robustness=True)
    both = with_inner_loops(cases, ("paper", "retuned"))
    retuned = [c for c in both if c.inner == "retuned"]
    assert both[:len(cases)] == cases
    # comp at 0 kg, and the undamaged comp baseline the robustness cases add at 7.5 t.
    assert [(c.record, c.mass_kg, c.method) for c in retuned] == [("elcentro", 0.0, "comp"),
                                                                 ("elcentro", 7500.0, "comp")]
    assert all(c.plant == "committed" and not (c.damage or c.adaptive) for c in retuned)
    only = with_inner_loops(cases, ("retuned",))
    assert [c.inner for c in only] == ["retuned", "retuned"]


def test_inner_loop_table_puts_each_loop_in_its_own_column():
    rows = [{"method": "comp", "controller": "mrac+tvc", "mass_kg": 0.0, "inner": inner, "nrms_time_pct": v}
            for inner, v in (("paper", 1.0), ("paper", 3.0), ("retuned", 0.5))]
    md = _inner_md(rows).splitlines()
    assert md[2] == "| method | controller | mass [kg] | paper | retuned |"
    assert md[4] == "| comp | mrac+tvc | 0 | 2.00 | 0.50 |"
