"""The README's configuration reference is the one the service's loader defines."""

from pathlib import Path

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
