"""The suite runs two test files at a time (pytest-xdist, ``--dist loadfile`` in pyproject), which is
safe only while no two test files bind the same loopback port. This test reads every file under
tests/ and fails when a port-range literal (14000..29999, in steps of 10) appears in two of them."""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

TESTS = Path(__file__).resolve().parent
# five-digit literals in the range that are not ports: a count, and PX4's force-disarm magic (param2)
NOT_PORTS = {20000, 21196}
LITERAL = re.compile(r"(?<![\d.])(1[4-9]\d{3}|2\d{4})(?![\d.])")
# ports every file may name without binding them (PX4/MAVLink conventions asserted by config tests)
CONVENTIONS = range(14540, 14560)


def port_blocks(text: str) -> set[int]:
    """Blocks of 10 (port // 10 * 10) of the port-like literals in ``text``."""
    out = set()
    for m in LITERAL.finditer(text):
        v = int(m.group(1))
        if v not in NOT_PORTS and v not in CONVENTIONS:
            out.add(v // 10 * 10)
    return out


def test_port_blocks_reads_literals_and_skips_the_known_constants():
    assert port_blocks('"--api-port-base", "22420", x=21196, n > 20000, 14550, 1.23456') == {22420}


def test_no_two_test_files_share_a_port_block():
    owners: dict[int, set[str]] = defaultdict(set)
    for f in sorted(TESTS.glob("*.py")):
        if f.name == Path(__file__).name:
            continue
        for block in port_blocks(f.read_text()):
            owners[block].add(f.name)
    shared = {b: sorted(fs) for b, fs in owners.items() if len(fs) > 1}
    assert not shared, f"port blocks named in more than one test file (they may run at once): {shared}"
