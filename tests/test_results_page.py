"""docs/results.md is what `make results` writes from the stored reports: never edited by hand, never stale."""
from experiments import results


def test_results_page_is_regenerated_from_the_stored_reports():
    assert results.PAGE.read_text() == results.page(), "docs/results.md is out of date: run make results"


def test_every_run_of_record_rate_carries_its_interval():
    text = results.page()
    rows = [line for line in text.splitlines() if line.startswith("| ") and "/" in line and "---" not in line]
    assert rows
    for line in rows:
        for cell in line.split("|")[2:-1]:
            if "/" in cell and cell.strip() != "-":
                assert "%)" in cell, cell  # k/n (lo-hi %)
