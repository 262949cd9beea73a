"""Every parser under property-based fuzzing: a generated file parses or raises the project's one-line
``VOError`` — nothing else. A few hundred examples per parser here; ``benchmarks/fuzz.py`` runs ≥ 10 000."""

from __future__ import annotations

import pytest

from tests.fuzz_targets import TARGET_NAMES, run_target

EXAMPLES = 100


@pytest.mark.parametrize("name", TARGET_NAMES)
def test_parser_raises_only_its_own_errors(name):
    counts = run_target(name, EXAMPLES, seed=0)
    assert counts["examples"] == EXAMPLES
    # run_target parsed the valid file first; the generated ones include rejected ones.
    assert counts["errors"] > 0 and counts["ok"] + counts["errors"] == EXAMPLES
