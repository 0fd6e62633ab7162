"""README.md carries no hand-typed measured figure: a percentage or a timing appears only inside a block a
script writes (``<!-- name:begin -->`` ... ``<!-- name:end -->``, e.g. scripts/register_testset.py's) or
inside a fenced code block. Measured results live in benchmarks/README.md (generated) and in the dated
notes under benchmarks/notes/."""

from __future__ import annotations

import re

import pytest

from dmm_align.paths import REPO_ROOT

# a generated block, its name repeated at its end; then a fenced code block (``` ... ```)
GENERATED = re.compile(r"<!-- ([\w-]+):begin -->.*?<!-- \1:end -->", re.S)
FENCED = re.compile(r"^```.*?^```", re.S | re.M)
# what a measurement looks like: "12.5 %", "3 min 34 s", "26 minutes", "0.40 s", "3.76 ms"
MEASURED = re.compile(
    r"\d(?:[\d,]*\d)?(?:\.\d+)?\s*(?:%|(?:ms|s|sec|seconds?|min|minutes?|h|hours?)\b)", re.I
)


def _blank(match: re.Match[str]) -> str:
    return "\n" * match.group(0).count("\n")  # keeps the line numbers of what follows


def hand_typed(text: str) -> str:
    """``text`` with its generated blocks and fenced code blocks blanked: what a person typed."""
    return FENCED.sub(_blank, GENERATED.sub(_blank, text))


def measured_figures(text: str) -> list[str]:
    """Each line of the hand-typed part of ``text`` that holds a percentage or a timing, with its number."""
    return [f"line {number}: {line.strip()}"
            for number, line in enumerate(hand_typed(text).splitlines(), 1) if MEASURED.search(line)]


@pytest.mark.parametrize("figure", ["RR 12.5 %", "PIR 6.3%", "3 min 34 s", "about 26 minutes", "0.40 s / pair",
                                    "3.76 ms", "1,915 s"])
def test_a_measured_figure_is_found(figure: str) -> None:
    assert measured_figures(f"Some prose: {figure}.\n")


@pytest.mark.parametrize("fact", ["a 2.5 cm voxel", "3000 steps", "IR >= 0.1", "8 px", "50000 iterations",
                                  "Python >= 3.10", "their 95th percentile", "frames 425-599", "Tables 1-6"])
def test_a_configuration_fact_is_not_a_measured_figure(fact: str) -> None:
    assert not measured_figures(f"Some prose: {fact}.\n")


def test_generated_and_fenced_blocks_are_left_out() -> None:
    text = ("before\n<!-- results:begin -->\nRR 12.5 %\n<!-- results:end -->\n"
            "```\nsuccess: true; RANSAC inliers 24 of 100 (24.0 %)\n```\nafter 3 s\n")
    assert measured_figures(text) == ["line 8: after 3 s"]
    # an unclosed block hides nothing: a begin without its own end is prose
    assert measured_figures("<!-- a:begin -->\nRR 12.5 %\n<!-- b:end -->\n")


def test_readme_has_no_hand_typed_measured_figure() -> None:
    figures = measured_figures((REPO_ROOT / "README.md").read_text())
    assert not figures, (
        "README.md has measured figures outside a generated block; put them in a block a script writes, or "
        "in benchmarks/README.md (generated) or a dated note under benchmarks/notes/:\n" + "\n".join(figures)
    )
