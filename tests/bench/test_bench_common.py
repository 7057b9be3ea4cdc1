"""The benchmarks' shared table printer and best-of timing."""

from __future__ import annotations

import pytest

from trajcast.bench.common import best_of, format_table, print_table


def test_columns_are_as_wide_as_their_widest_cell_and_aligned_by_spec() -> None:
    lines = format_table(("case", "N", "rate /s"), [("a", 5, 1234.5), ("longer case", 10_000, None)], ("<", ">", ">,.0f"))
    assert lines == [
        "case            N rate /s",
        "-------------------------",
        "a               5   1,234",
        "longer case 10000       -",
    ]


def test_markdown_tables_have_a_rule_per_column() -> None:
    lines = format_table(("case", "ms"), [("baseline", 2.25), ("flood", None)], ("<", "<.1f"), markdown=True)
    assert lines == ["| case     | ms  |", "|----------|-----|", "| baseline | 2.2 |", "| flood    | -   |"]


def test_print_table_prints_the_lines(capsys: pytest.CaptureFixture[str]) -> None:
    print_table(("x",), [(1,), (22,)], (">",))
    assert capsys.readouterr().out == " x\n--\n 1\n22\n"


@pytest.mark.parametrize(("headers", "specs", "needle"), [(("a", "b"), ("<",), "2 headers but 1"), (("a",), (".1f",), "starts with < or >")])
def test_bad_specs_are_refused(headers: tuple[str, ...], specs: tuple[str, ...], needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        format_table(headers, [], specs)


def test_best_of_is_the_shortest_call() -> None:
    calls: list[int] = []
    assert 0.0 <= best_of(lambda: calls.append(1), 3) < 1.0
    assert len(calls) == 3
