"""The browser console end to end: a real `shaketable serve` (sim driver), a real
`shaketable console`, and Debian's headless Chromium driven by Playwright.

Every assertion reads what the page shows (text in the header, the panel, the preview, the
history), not only the HTTP replies.  The expected numbers come from the service's own
answers over the operator protocol (an independent client) or from the motion library the
service uses, never from the page's code.
"""

from __future__ import annotations

import re

import pytest

from controller.console import harness as H

REASON = H.chromium_missing()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"browser tests need Chromium: {REASON}")

RECORD = "nacc1"            # synthetic, so the tests need no record files


@pytest.fixture(scope="module")
def page():
    with H.launch_chromium() as p:
        p.set_default_timeout(15_000)
        yield p


def _stack(tmp_path_factory, name: str, sections: dict):
    folder = tmp_path_factory.mktemp(name)
    svc = H.start_service(folder, sections)
    try:
        con = H.start_console(folder, svc)
    except BaseException:
        svc.close()
        raise
    return svc, con


@pytest.fixture(scope="module")
def timer_stack(tmp_path_factory):
    # The timer clock paces the loop in real time, so a run lasts as long as its record.
    # max_consecutive_overruns is raised because this machine's cores are shared with other
    # jobs: the test is about the console, not about the loop's timing.
    svc, con = _stack(tmp_path_factory, "timer", {"loop": {"clock": "timer", "max_consecutive_overruns": 100000}})
    yield svc, con
    con.close()
    svc.close()


@pytest.fixture(scope="module")
def lockstep_stack(tmp_path_factory):
    # A low acceleration limit makes the supervisor stop the run: the trip under test.
    svc, con = _stack(tmp_path_factory, "lockstep", {"loop": {"clock": "lockstep"},
                                                     "safety": {"accel_limit_m_s2": 2.0}})
    yield svc, con
    con.close()
    svc.close()


def _confirm(page, button: str) -> None:
    page.click(button)
    page.wait_for_selector("#modal:not([hidden])")
    page.click("#modal-ok")


def _state(page, want: str, timeout_ms: int = 15_000) -> None:
    try:
        page.wait_for_function(f"document.getElementById('state').textContent === {want!r}", timeout=timeout_ms)
    except Exception:
        pytest.fail(f"state {page.inner_text('#state')!r}, not {want!r}; the page says: {page.inner_text('#message')!r}")


def _run_ended(page) -> None:
    page.wait_for_function("document.getElementById('message').textContent.startsWith('run ')"
                           " && document.getElementById('message').textContent.includes('ended')", timeout=20_000)


def _service_status(svc):
    from controller.service.client import OperatorClient

    with OperatorClient(svc.command, timeout_s=5.0) as c:
        return c.check("status")


def _load_through_page(page, record: str, scale: float, mass_kg: float) -> str:
    page.click("#tabs button[data-tab=load]")
    page.wait_for_selector(f"#load-record option[value='{record}']", state="attached")
    page.select_option("#load-record", record)
    page.fill("#load-scale", str(scale))
    page.fill("#load-mass", str(mass_kg))
    page.click("#btn-preview")
    page.wait_for_function("!document.getElementById('preview-verdict').textContent.startsWith('computing')"
                           f" && document.getElementById('plot-preview').dataset.record === '{record}'"
                           f" && Number(document.getElementById('plot-preview').dataset.scale) === {scale}")
    return page.inner_text("#preview-verdict")


def test_load_preview_arm_start_stop_abort(page, timer_stack):
    from controller import motion
    from drivers.rig import load_rig

    svc, con = timer_stack
    page.goto(con.url)
    _state(page, "IDLE")
    assert "connected" in page.inner_text("#link")

    # An infeasible scale: the preview says so, and the service's refusal is shown as it is.
    verdict = _load_through_page(page, RECORD, 10.0, 0.0)
    assert verdict.startswith("NOT feasible")
    page.click("#btn-load")
    page.wait_for_function("document.getElementById('message').textContent.includes('refused')")
    assert re.search(r"load refused: infeasible: .*largest scale", page.inner_text("#message"))

    # The preview at a feasible scale, against the same library the service uses.
    scale, mass = 0.5, 2000.0
    verdict = _load_through_page(page, RECORD, scale, mass)
    expected = motion.check_feasibility(motion.prepare(motion.resolve(RECORD), 1000, scale=scale),
                                        load_rig(), mass, raise_if_infeasible=False)
    assert verdict.startswith("Feasible")
    assert float(page.inner_text("#preview-max-scale")) == pytest.approx(expected.max_scale, rel=1e-3)
    rows = page.locator("#preview-table tbody tr")
    assert rows.count() == 3
    stroke_row = page.inner_text("#preview-table tr[data-quantity='table displacement']")
    assert f"{1000 * expected.checks[0].demand:.1f} mm" in stroke_row

    page.click("#btn-load")
    page.wait_for_function("document.getElementById('message').textContent.startsWith('load: ok')", timeout=30_000)
    loaded = _service_status(svc)["loaded"]
    assert loaded["record"] == RECORD and loaded["scale"] == scale and loaded["mass_kg"] == mass

    page.click("#tabs button[data-tab=live]")
    page.wait_for_function(f"document.getElementById('p-loaded').textContent.startsWith('{RECORD}')")
    # A confirmation guards arm: cancelling it sends nothing.
    page.click("#btn-arm")
    page.click("#modal-cancel")
    assert _service_status(svc)["state"] == "IDLE"
    _confirm(page, "#btn-arm")
    _state(page, "ARMED")
    _confirm(page, "#btn-start")
    _state(page, "RUNNING")
    # The plots update: the newest sample's time moves on, and the panel shows progress.  The
    # sim plant's clock restarts with the run, so the start time is read from a run sample.
    page.wait_for_function("document.getElementById('plots').dataset.lastState === 'RUNNING'")
    t0 = float(page.get_attribute("#plots", "data-last-t") or "0")
    page.wait_for_function(f"Number(document.getElementById('plots').dataset.lastT) > {t0 + 1.0}")
    assert int(page.get_attribute("#plots", "data-points")) > 20
    assert re.fullmatch(r"\s*\d+\.\d %", page.inner_text("#p-progress"))
    assert re.fullmatch(r"[+−]\s*\d+\.\d\d mm", page.inner_text("#p-disp").strip())
    assert "stroke" in page.inner_text("#limits")
    # The valve mode comes with the once-a-second status snapshot.
    page.wait_for_function("document.getElementById('p-valve-mode').textContent === 'active'")

    page.click("#btn-stop")        # a program stop needs no confirmation
    _state(page, "ARMED", timeout_ms=20_000)
    assert _service_status(svc)["last_run"]["end_reason"] == "stopped"

    _confirm(page, "#btn-start")
    _state(page, "RUNNING")
    page.click("#abort")           # no confirmation: at once
    _state(page, "FAULT", timeout_ms=5_000)
    page.wait_for_selector("#trips li[data-cause='operator_abort']")
    assert _service_status(svc)["state"] == "FAULT"
    _run_ended(page)                # the recording goes on for post_trip_s after a trip
    assert "interlock:operator_abort" in page.inner_text("#message")
    _confirm(page, "#btn-reset")
    _state(page, "IDLE")


def test_trip_and_history(page, lockstep_stack):
    svc, con = lockstep_stack
    page.goto(con.url)
    _state(page, "IDLE")
    _load_through_page(page, RECORD, 1.0, 0.0)
    page.click("#btn-load")
    page.wait_for_function("document.getElementById('message').textContent.startsWith('load: ok')", timeout=30_000)
    page.click("#tabs button[data-tab=live]")
    _confirm(page, "#btn-arm")
    _state(page, "ARMED")
    _confirm(page, "#btn-start")
    # The acceleration limit (2 m/s^2, reached 6 s in) is below the peak (2.6 m/s^2): a program stop.
    page.wait_for_selector("#trips li[data-cause='acceleration']", timeout=30_000)
    trip = page.inner_text("#trips li[data-cause='acceleration']")
    assert "program_stop" in trip
    last = None
    for _ in range(100):
        last = _service_status(svc)["last_run"]
        if last:
            break
        page.wait_for_timeout(200)
    assert last and last["end_reason"].endswith("acceleration")

    page.click("#tabs button[data-tab=history]")
    page.wait_for_selector("#runs tbody tr")
    name = page.get_attribute("#runs tbody tr", "data-run")
    assert name == last["recording"].rsplit("/", 1)[-1]
    assert "acceleration" in page.inner_text("#runs tbody tr")
    page.click("#runs tbody tr")
    try:
        page.wait_for_function("document.getElementById('report-title').textContent.includes('NRMS')",
                               timeout=60_000)
    except Exception:
        pytest.fail(f"no report; the page says: {page.inner_text('#report-title')!r}")
    assert page.inner_text("#report-title").startswith(f"{RECORD}, 0 kg")
    assert "acceleration" in page.inner_text("#report-trips")
    assert re.search(r"time-domain NRMS\s+\d+\.\d{3} %", page.inner_text("#report-metrics"))
    # The figures are real PNGs the browser decoded, and a recorded channel is plotted.
    page.wait_for_function("[...document.querySelectorAll('#report-figures img')].length >= 3 && "
                           "[...document.querySelectorAll('#report-figures img')].every(i => i.complete && i.naturalWidth > 0)")
    page.wait_for_function("Number(document.getElementById('plot-channel').dataset.points) > 100")
    page.select_option("#report-channel", "disp_m")
    page.wait_for_function("document.getElementById('plot-channel').dataset.channel === 'disp_m'")
