"""The README's console screenshots, taken from a real service, console and browser.

    python -m controller.console.shots docs/img

Plays the synthetic record ``nacc1`` (scale 0.5, 2000 kg specimen, MRAC + TVC) on the sim
driver in real time and writes ``console_load.png`` (the feasibility preview),
``console_live.png`` (the live view mid-run) and ``console_report.png`` (the run's report in
the history) into the given folder.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path


def take(out: Path) -> list[Path]:
    from controller.console import harness as H

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="shaketable-shots-") as tmp:
        svc = H.start_service(Path(tmp), {"loop": {"clock": "timer"}})
        con = H.start_console(Path(tmp), svc)
        try:
            with H.launch_chromium((1500, 1050)) as page:
                page.set_default_timeout(60_000)
                page.goto(con.url)
                page.wait_for_function("document.getElementById('link').textContent.startsWith('connected')")
                page.click("#tabs button[data-tab=load]")
                page.wait_for_selector("#load-record option[value='nacc1']", state="attached")
                page.select_option("#load-record", "nacc1")
                page.fill("#load-scale", "0.5")
                page.fill("#load-mass", "2000")
                page.click("#btn-preview")
                page.wait_for_function("document.getElementById('plot-preview').dataset.record === 'nacc1'")
                page.screenshot(path=str(out / "console_load.png"))
                page.click("#btn-load")
                page.wait_for_function("document.getElementById('message').textContent.startsWith('load: ok')")
                page.click("#tabs button[data-tab=live]")
                for button in ("#btn-arm", "#btn-start"):
                    page.click(button)
                    page.click("#modal-ok")
                page.wait_for_function("document.getElementById('state').textContent === 'RUNNING'")
                page.wait_for_timeout(9000)
                page.screenshot(path=str(out / "console_live.png"))
                page.wait_for_function("document.getElementById('state').textContent === 'ARMED'")
                page.wait_for_timeout(1500)
                page.click("#tabs button[data-tab=history]")
                page.click("#runs tbody tr")
                page.wait_for_function("document.getElementById('report-title').textContent.includes('NRMS')")
                page.wait_for_function("[...document.querySelectorAll('#report-figures img')]"
                                       ".every(i => i.complete && i.naturalWidth > 0)")
                page.screenshot(path=str(out / "console_report.png"))
        finally:
            con.close()
            svc.close()
    return [out / n for n in ("console_load.png", "console_live.png", "console_report.png")]


if __name__ == "__main__":
    for p in take(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/img")):
        print(p)
