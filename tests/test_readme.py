"""The README's configuration reference is the one the service's loader defines, its set-up
is the two commands, and its Python API examples run as printed."""

from pathlib import Path

import pytest

from controller.service.config import reference_markdown

README = Path(__file__).resolve().parents[1] / "README.md"


def test_config_reference_in_readme_is_current():
    text = README.read_text()
    start, end = "<!-- config-reference:start -->", "<!-- config-reference:end -->"
    block = text[text.index(start) + len(start):text.index(end)].strip()
    assert block == reference_markdown().strip(), (
        "README's configuration section is out of date: paste reference_markdown() between the markers")


def test_readme_has_exactly_the_two_setup_commands():
    text = README.read_text()
    setup = text[text.index("## Set-up"):text.index("## Command line")]
    blocks = [b.strip() for b in setup.split("```")[1::2]]
    assert blocks == ["./run demo", "./run test"]
    ci = (README.parent / ".ci" / "run").read_text()
    assert "./run test" in ci


def test_python_api_examples_run_and_show_what_they_say(shared_dir):
    """The code of "Identification, compensation and iteration against any plant", run as
    printed: the tracking feedforward on the damaged outside plant beats the fixed drive."""
    import re

    import numpy as np

    text = README.read_text()
    section = text[text.index("### Identification, compensation and iteration against any plant"):
                   text.index("`run_case` brings the table back")]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 3
    ns: dict = {}
    exec(compile("\n".join(blocks), "README.md", "exec"), ns)
    from controller.metrics import nrms_time_pct
    from controller.runner import run_case
    tracked = nrms_time_pct(ns["desired"], ns["res"].acc_m_s2)
    ns["lin"].load(ns["drive"])
    fixed = nrms_time_pct(ns["desired"], run_case(ns["lin"], ns["Damaged"](
        rate_hz=1000.0, specimen_mass_kg=7500.0, seed=2)).acc_m_s2)
    assert ns["ff"].estimator.resets == 1
    assert tracked < 0.5 * fixed
    # The plant's damaged specimen: 5 Hz * sqrt(0.6).
    assert np.sqrt(ns["ff"].theta_log[-1][2]) / (2 * np.pi) == pytest.approx(5.0 * np.sqrt(0.6), rel=0.01)
